// Command flamenco_test compiles a Flamenco 3 job type script the way the Manager does:
// in goja, with stand-ins for the Manager's `author`, `path` and `print` (the names and
// behaviour of Flamenco's job-type documentation), and a job whose settings come from
// JSON, so numbers arrive as float64 like the Manager's do.
//
//	go run . -script ../../flamenco/photon_gather_bake.js -settings job.json -out tasks.json
//
// writes the compiled tasks (name, type, commands, dependencies) as JSON; the tests in
// jobtype_test.go assert on them, and tests/test_flamenco_job.py runs them in dependency
// order with the bpy-module runner.
package main

import (
	"encoding/json"
	"flag"
	"fmt"
	"os"
	"path"
	"strings"

	"github.com/dop251/goja"
)

// Command is author.Command(name, parameters).
type Command struct {
	Name       string                 `json:"name"`
	Parameters map[string]interface{} `json:"parameters"`
}

// Task is author.Task(name, type), with the methods the scripts call.
type Task struct {
	Name         string     `json:"name"`
	Type         string     `json:"type"`
	Commands     []*Command `json:"commands"`
	Dependencies []*Task    `json:"-"`
}

func (t *Task) AddCommand(c *Command) { t.Commands = append(t.Commands, c) }
func (t *Task) AddDependency(d *Task) { t.Dependencies = append(t.Dependencies, d) }

// Job is the `job` compileJob receives.
type Job struct {
	Name     string                 `json:"name"`
	Settings map[string]interface{} `json:"settings"`
	Tasks    []*Task                `json:"-"`
}

func (j *Job) AddTask(t *Task) { j.Tasks = append(j.Tasks, t) }

// CompiledTask is what the JSON output holds per task.
type CompiledTask struct {
	Name      string     `json:"name"`
	Type      string     `json:"type"`
	Commands  []*Command `json:"commands"`
	DependsOn []string   `json:"depends_on"`
}

// Compiled is a compiled job: its tasks in the order the script added them, and the
// script's JOB_TYPE.
type Compiled struct {
	Tasks   []CompiledTask         `json:"tasks"`
	JobType map[string]interface{} `json:"job_type"`
	Printed []string               `json:"printed"`
}

func newVM(printed *[]string) *goja.Runtime {
	vm := goja.New()
	vm.SetFieldNameMapper(goja.UncapFieldNameMapper())
	author := map[string]interface{}{
		"Task": func(name, taskType string) *Task { return &Task{Name: name, Type: taskType} },
		"Command": func(name string, params map[string]interface{}) *Command {
			return &Command{Name: name, Parameters: params}
		},
	}
	stem := func(p string) string {
		base := path.Base(p)
		return strings.TrimSuffix(base, path.Ext(base))
	}
	pathModule := map[string]interface{}{
		"join":     func(parts ...string) string { return path.Join(parts...) },
		"basename": path.Base,
		"dirname":  path.Dir,
		"stem":     stem,
	}
	must(vm.Set("author", author))
	must(vm.Set("path", pathModule))
	must(vm.Set("print", func(args ...interface{}) {
		*printed = append(*printed, fmt.Sprintln(args...))
	}))
	return vm
}

func must(err error) {
	if err != nil {
		panic(err)
	}
}

// Compile runs `script`'s compileJob on a job with `settings` (as JSON text).
func Compile(script []byte, settingsJSON []byte) (*Compiled, error) {
	var settings map[string]interface{}
	if err := json.Unmarshal(settingsJSON, &settings); err != nil {
		return nil, fmt.Errorf("settings JSON: %w", err)
	}
	printed := []string{}
	vm := newVM(&printed)
	if _, err := vm.RunScript("job_type.js", string(script)); err != nil {
		return nil, err
	}
	compileJob, ok := goja.AssertFunction(vm.Get("compileJob"))
	if !ok {
		return nil, fmt.Errorf("the script has no compileJob function")
	}
	job := &Job{Name: "test job", Settings: settings}
	if _, err := compileJob(goja.Undefined(), vm.ToValue(job)); err != nil {
		return nil, err
	}
	out := &Compiled{Printed: printed}
	if jt := vm.Get("JOB_TYPE"); jt != nil {
		out.JobType, _ = jt.Export().(map[string]interface{})
	}
	for _, t := range job.Tasks {
		ct := CompiledTask{Name: t.Name, Type: t.Type, Commands: t.Commands, DependsOn: []string{}}
		for _, d := range t.Dependencies {
			ct.DependsOn = append(ct.DependsOn, d.Name)
		}
		out.Tasks = append(out.Tasks, ct)
	}
	return out, nil
}

// ErrorText is what the Manager shows for a failed compile: a thrown value's text.
func ErrorText(err error) string {
	if exc, ok := err.(*goja.Exception); ok {
		return exc.Value().String()
	}
	return err.Error()
}

func main() {
	script := flag.String("script", "../../flamenco/photon_gather_bake.js", "job type script")
	settings := flag.String("settings", "", "JSON file of the job's settings")
	outFile := flag.String("out", "", "where to write the compiled tasks (JSON)")
	flag.Parse()
	src, err := os.ReadFile(*script)
	must(err)
	js, err := os.ReadFile(*settings)
	must(err)
	compiled, err := Compile(src, js)
	if err != nil {
		fmt.Fprintln(os.Stderr, "compile error:", ErrorText(err))
		os.Exit(1)
	}
	data, err := json.MarshalIndent(compiled, "", "  ")
	must(err)
	must(os.WriteFile(*outFile, data, 0o644))
}
