package main

import (
	"os"
	"reflect"
	"strings"
	"testing"
)

const scriptPath = "../../flamenco/photon_gather_bake.js"

func compileWith(t *testing.T, settings string) *Compiled {
	t.Helper()
	src, err := os.ReadFile(scriptPath)
	if err != nil {
		t.Fatal(err)
	}
	compiled, err := Compile(src, []byte(settings))
	if err != nil {
		t.Fatalf("compile failed: %s", ErrorText(err))
	}
	return compiled
}

func compileError(t *testing.T, settings string) string {
	t.Helper()
	src, err := os.ReadFile(scriptPath)
	if err != nil {
		t.Fatal(err)
	}
	_, err = Compile(src, []byte(settings))
	if err == nil {
		t.Fatalf("settings %s compiled; they should be refused", settings)
	}
	return ErrorText(err)
}

// args returns a command's args, failing unless every one is a string: the Worker would
// format any other value the Go way (1e+06).
func args(t *testing.T, task CompiledTask) []string {
	t.Helper()
	if len(task.Commands) != 1 {
		t.Fatalf("task %s has %d commands, want 1", task.Name, len(task.Commands))
	}
	c := task.Commands[0]
	if c.Name != "blender-render" {
		t.Fatalf("task %s runs %q, want blender-render", task.Name, c.Name)
	}
	p := c.Parameters
	if p["exe"] != "{blender}" || p["exeArgs"] != "{blenderArgs}" {
		t.Fatalf("task %s: exe %v exeArgs %v", task.Name, p["exe"], p["exeArgs"])
	}
	if before, ok := p["argsBefore"].([]interface{}); !ok || len(before) != 0 {
		t.Fatalf("task %s: argsBefore %#v, want []", task.Name, p["argsBefore"])
	}
	raw, ok := p["args"].([]interface{})
	if !ok {
		t.Fatalf("task %s: args %#v is not a list", task.Name, p["args"])
	}
	out := []string{}
	for _, a := range raw {
		s, ok := a.(string)
		if !ok {
			t.Fatalf("task %s: argument %#v (%T) is not a string", task.Name, a, a)
		}
		if strings.Contains(s, "e+") {
			t.Fatalf("task %s: argument %q is a number in exponent form", task.Name, s)
		}
		out = append(out, s)
	}
	if len(out) < 2 || out[0] != "--command" || out[1] != "photon_gather" {
		t.Fatalf("task %s: args %v do not start with --command photon_gather", task.Name, out)
	}
	return out[2:]
}

func TestJobTypeSettings(t *testing.T) {
	c := compileWith(t, `{"blendfile": "/farm/a.blend", "output_dir": "/farm/out",
		"photons": 1000, "resolution": 64, "tasks": 2}`)
	settings, _ := c.JobType["settings"].([]interface{})
	if c.JobType["label"] != "Photon Gather Bake" {
		t.Fatalf("label %v", c.JobType["label"])
	}
	byKey := map[string]map[string]interface{}{}
	for _, s := range settings {
		m := s.(map[string]interface{})
		byKey[m["key"].(string)] = m
		if d, _ := m["description"].(string); d == "" {
			t.Errorf("setting %v has no description", m["key"])
		}
	}
	want := map[string]string{"blendfile": "string", "output_dir": "string",
		"photons": "int32", "resolution": "int32", "tasks": "int32"}
	for key, typ := range want {
		s, ok := byKey[key]
		if !ok {
			t.Fatalf("no setting %q", key)
		}
		if s["type"] != typ {
			t.Errorf("setting %q is %v, want %s", key, s["type"], typ)
		}
		if key != "blendfile" && s["label"] == nil {
			t.Errorf("setting %q has no label", key)
		}
	}
	defaults := map[string]int64{"photons": 1000000, "resolution": 256, "tasks": 4}
	for key, d := range defaults {
		if got := byKey[key]["default"]; got != d {
			t.Errorf("setting %q default %v (%T), want %d", key, got, got, d)
		}
	}
}

func TestSplitBakeTasks(t *testing.T) {
	// JSON numbers are float64, as the Manager's settings are.
	c := compileWith(t, `{"blendfile": "/farm/level.blend", "output_dir": "/farm/out",
		"photons": 1000000, "resolution": 512, "tasks": 3}`)
	names := []string{}
	for _, task := range c.Tasks {
		names = append(names, task.Name)
		if task.Type != "blender" {
			t.Errorf("task %s has type %q", task.Name, task.Type)
		}
		if bf := task.Commands[0].Parameters["blendfile"]; bf != "/farm/level.blend" {
			t.Errorf("task %s blendfile %v", task.Name, bf)
		}
	}
	wantNames := []string{"prepare", "trace-1-of-3", "trace-2-of-3", "trace-3-of-3", "merge"}
	if !reflect.DeepEqual(names, wantNames) {
		t.Fatalf("tasks %v, want %v", names, wantNames)
	}
	wantArgs := [][]string{
		{"farm-prepare", "--photons", "1000000", "--resolution", "512", "--output", "/farm/out"},
		{"farm-trace", "--part", "1", "--parts", "3", "--output", "/farm/out"},
		{"farm-trace", "--part", "2", "--parts", "3", "--output", "/farm/out"},
		{"farm-trace", "--part", "3", "--parts", "3", "--output", "/farm/out"},
		{"farm-merge", "--output", "/farm/out"},
	}
	wantDeps := [][]string{{}, {"prepare"}, {"prepare"}, {"prepare"},
		{"trace-1-of-3", "trace-2-of-3", "trace-3-of-3"}}
	for i, task := range c.Tasks {
		if got := args(t, task); !reflect.DeepEqual(got, wantArgs[i]) {
			t.Errorf("task %s args %v, want %v", task.Name, got, wantArgs[i])
		}
		if !reflect.DeepEqual(task.DependsOn, wantDeps[i]) {
			t.Errorf("task %s depends on %v, want %v", task.Name, task.DependsOn, wantDeps[i])
		}
	}
}

func TestLargeNumbersStayDigits(t *testing.T) {
	c := compileWith(t, `{"blendfile": "/f.blend", "output_dir": "/o",
		"photons": 1e9, "resolution": 8192, "tasks": 256}`)
	if len(c.Tasks) != 258 {
		t.Fatalf("%d tasks, want prepare + 256 + merge", len(c.Tasks))
	}
	if got := args(t, c.Tasks[0]); got[2] != "1000000000" || got[4] != "8192" {
		t.Fatalf("prepare args %v", got)
	}
	if got := args(t, c.Tasks[256]); got[2] != "256" || got[4] != "256" {
		t.Fatalf("last trace args %v", got)
	}
}

func TestOneTaskIsAPlainBake(t *testing.T) {
	c := compileWith(t, `{"blendfile": "/f.blend", "output_dir": "/o",
		"photons": 2000000, "resolution": 128, "tasks": 1}`)
	if len(c.Tasks) != 1 || c.Tasks[0].Name != "bake" {
		t.Fatalf("tasks %+v", c.Tasks)
	}
	want := []string{"bake", "--photons", "2000000", "--resolution", "128", "--output", "/o"}
	if got := args(t, c.Tasks[0]); !reflect.DeepEqual(got, want) {
		t.Fatalf("args %v, want %v", got, want)
	}
}

func TestFilesModeBakesEachFile(t *testing.T) {
	c := compileWith(t, `{"mode": "FILES", "blendfile": "/farm/current.blend",
		"blendfiles": "/farm/levels/a.blend; /farm/levels/b.blend", "output_dir": "/farm/out",
		"photons": 300000, "resolution": 64, "tasks": 2}`)
	names := []string{}
	for _, task := range c.Tasks {
		names = append(names, task.Name)
	}
	want := []string{"a-prepare", "a-trace-1-of-2", "a-trace-2-of-2", "a-merge",
		"b-prepare", "b-trace-1-of-2", "b-trace-2-of-2", "b-merge"}
	if !reflect.DeepEqual(names, want) {
		t.Fatalf("tasks %v, want %v", names, want)
	}
	if got := args(t, c.Tasks[4]); !reflect.DeepEqual(got, []string{"farm-prepare",
		"--photons", "300000", "--resolution", "64", "--output", "/farm/out/b"}) {
		t.Fatalf("b-prepare args %v", got)
	}
	if bf := c.Tasks[7].Commands[0].Parameters["blendfile"]; bf != "/farm/levels/b.blend" {
		t.Fatalf("b-merge blendfile %v", bf)
	}
	if !reflect.DeepEqual(c.Tasks[7].DependsOn, []string{"b-trace-1-of-2", "b-trace-2-of-2"}) {
		t.Fatalf("b-merge depends on %v", c.Tasks[7].DependsOn)
	}
	one := compileWith(t, `{"mode": "FILES", "blendfile": "/x.blend",
		"blendfiles": "/l/a.blend;/l/b.blend", "output_dir": "/o", "photons": 10,
		"resolution": 64, "tasks": 1}`)
	if len(one.Tasks) != 2 || one.Tasks[0].Name != "a-bake" || one.Tasks[1].Name != "b-bake" ||
		len(one.Tasks[1].DependsOn) != 0 {
		t.Fatalf("one task per file: %+v", one.Tasks)
	}
}

func TestBadSettingsAreRefusedClearly(t *testing.T) {
	base := `"blendfile": "/f.blend", "output_dir": "/o", "resolution": 64, "tasks": 2`
	cases := map[string]string{
		`{` + base + `, "photons": 0}`:      "'photons' is 0; it must be between 1 and 1000000000",
		`{` + base + `, "photons": 1.5}`:    "'photons' is \"1.5\"; it must be a whole number",
		`{` + base + `, "photons": "many"}`: "'photons' is \"many\"; it must be a whole number",
		`{` + base + `}`:                    "'photons' is missing",
		`{"blendfile": "/f.blend", "output_dir": "/o", "photons": 10, "resolution": 64, "tasks": 0}`:                                "'tasks' is 0; it must be between 1 and 256",
		`{"blendfile": "/f.blend", "output_dir": "/o", "photons": 10, "resolution": 9000, "tasks": 2}`:                              "'resolution' is 9000; it must be between 16 and 8192",
		`{"blendfile": "/f.blend", "output_dir": " ", "photons": 10, "resolution": 64, "tasks": 2}`:                                 "'output_dir' is empty",
		`{"blendfile": "/f.blend", "output_dir": "/o", "photons": 10, "resolution": 64, "tasks": 2, "mode": "ALL"}`:                 "'mode' is \"ALL\"; choose SPLIT or FILES",
		`{"mode": "FILES", "blendfiles": "", "output_dir": "/o", "photons": 10, "resolution": 64, "tasks": 2}`:                      "FILES mode needs 'blendfiles'",
		`{"mode": "FILES", "blendfiles": "/a/x.blend;/b/x.blend", "output_dir": "/o", "photons": 10, "resolution": 64, "tasks": 2}`: "names two files called x.blend",
		`{"mode": "FILES", "blendfiles": "/a/x.txt", "output_dir": "/o", "photons": 10, "resolution": 64, "tasks": 2}`:              "'/a/x.txt' in 'blendfiles' is not a .blend file",
	}
	for settings, want := range cases {
		got := compileError(t, settings)
		if !strings.HasPrefix(got, "Photon Gather: ") || !strings.Contains(got, want) {
			t.Errorf("settings %s: error %q, want it to say %q", settings, got, want)
		}
	}
}
