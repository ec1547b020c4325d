// SPDX-License-Identifier: GPL-3.0-or-later
//
// Photon Gather bake: a Flamenco 3 job type. Copy this file into the Manager's `scripts/`
// folder (beside flamenco-manager) and restart the Manager; the job type then shows in
// Blender's Flamenco add-on as "Photon Gather Bake".
//
// One bake spread over the farm (mode SPLIT):
//   prepare            farm-prepare: atlas, texel maps, settings -> OUTPUT/photon_gather_farm
//   trace-I-of-N       farm-trace --part I --parts N (N = `tasks`), each after prepare
//   merge              farm-merge: sums the parts, gathers, writes the EXRs and the baked
//                      .blend, after every trace task
// The result equals `blender -b FILE --command photon_gather bake --photons P
// --resolution R --output OUTPUT` bit for bit. Mode FILES bakes each .blend of a list
// as its own chain of tasks (or as one `bake` task where `tasks` is 1), into
// OUTPUT/<file name>.
//
// Every argument is a string formatted here: the Worker turns other values into text the
// Go way, and a number 1000000 would reach Blender as "1e+06".

const JOB_TYPE = {
    label: "Photon Gather Bake",
    description: "Bake Photon Gather lightmaps, the photons traced by several tasks",
    settings: [
        { key: "mode", label: "Mode", type: "string", default: "SPLIT",
          choices: ["SPLIT", "FILES"], visible: "submission",
          description: "SPLIT: one bake of this file, its photons split over 'Tasks' " +
                       "tracing tasks; FILES: bake every file of 'Blend Files', each as its own job part" },
        { key: "photons", label: "Photons", type: "int32", default: 1000000,
          propargs: { min: 1, max: 1000000000 }, visible: "submission",
          eval: "C.scene.photon_gather.photons",
          evalInfo: { showLinkButton: true, description: "The scene's Photons setting" },
          description: "Photons emitted from all lights together" },
        { key: "resolution", label: "Resolution", type: "int32", default: 256,
          propargs: { min: 16, max: 8192 }, visible: "submission",
          eval: "C.scene.photon_gather.resolution",
          evalInfo: { showLinkButton: true, description: "The scene's Resolution setting" },
          description: "Side of each lightmap image, in texels" },
        { key: "tasks", label: "Tasks", type: "int32", default: 4,
          propargs: { min: 1, max: 256 }, visible: "submission",
          description: "How many tracing tasks one bake is split into (1: one plain bake task)" },
        { key: "output_dir", label: "Output Folder", type: "string", subtype: "dir_path",
          required: true, visible: "submission",
          eval: "str(Path(abspath(C.scene.photon_gather.output_dir)))",
          evalInfo: { showLinkButton: true, description: "The scene's Output Folder" },
          description: "Where the lightmaps, the baked .blend and the tasks' shared files " +
                       "go: on storage every Worker reaches" },
        { key: "blendfiles", label: "Blend Files", type: "string", default: "",
          visible: "submission",
          description: "FILES mode: the .blend files to bake, separated by ';' (paths the " +
                       "Workers reach)" },

        // Automatically evaluated settings:
        { key: "blendfile", type: "string", required: true, visible: "web",
          description: "Path of the .blend file to bake" },
    ],
};

const PHOTONS_RANGE = [1, 1000000000];
const RESOLUTION_RANGE = [16, 8192];
const TASKS_RANGE = [1, 256];

function compileJob(job) {
    const settings = job.settings;
    const photons = intArg(settings.photons, "photons", PHOTONS_RANGE);
    const resolution = intArg(settings.resolution, "resolution", RESOLUTION_RANGE);
    const tasks = Number(intArg(settings.tasks, "tasks", TASKS_RANGE));
    const outputDir = textArg(settings.output_dir, "output_dir");
    const mode = settings.mode === undefined || settings.mode === "" ? "SPLIT" : settings.mode;

    if (mode === "SPLIT") {
        const blendfile = textArg(settings.blendfile, "blendfile");
        authorBake(job, blendfile, outputDir, photons, resolution, tasks, "");
    } else if (mode === "FILES") {
        const files = fileList(settings.blendfiles);
        const seen = {};
        for (const file of files) {
            const stem = path.stem(file);
            if (seen[stem]) {
                throw `Photon Gather: 'blendfiles' names two files called ${stem}.blend ` +
                      `(${seen[stem]} and ${file}); their lightmaps would overwrite each other`;
            }
            seen[stem] = file;
            authorBake(job, file, path.join(outputDir, stem), photons, resolution, tasks,
                       `${stem}-`);
        }
    } else {
        throw `Photon Gather: 'mode' is "${mode}"; choose SPLIT or FILES`;
    }
}

// The tasks of one bake of `blendfile` into `outputDir`: prepare -> trace tasks -> merge,
// or one `bake` task where `tasks` is 1.
function authorBake(job, blendfile, outputDir, photons, resolution, tasks, prefix) {
    const sizes = ["--photons", photons, "--resolution", resolution];
    const output = ["--output", outputDir];
    if (tasks === 1) {
        const bake = author.Task(`${prefix}bake`, "blender");
        bake.addCommand(photonGather(blendfile, ["bake"].concat(sizes, output)));
        job.addTask(bake);
        return [bake];
    }
    const prepare = author.Task(`${prefix}prepare`, "blender");
    prepare.addCommand(photonGather(blendfile, ["farm-prepare"].concat(sizes, output)));
    job.addTask(prepare);

    const merge = author.Task(`${prefix}merge`, "blender");
    merge.addCommand(photonGather(blendfile, ["farm-merge"].concat(output)));
    const parts = String(tasks);
    const traces = [];
    for (let i = 1; i <= tasks; i++) {
        const trace = author.Task(`${prefix}trace-${i}-of-${parts}`, "blender");
        trace.addCommand(photonGather(blendfile,
            ["farm-trace", "--part", String(i), "--parts", parts].concat(output)));
        trace.addDependency(prepare);
        job.addTask(trace);
        merge.addDependency(trace);
        traces.push(trace);
    }
    job.addTask(merge);
    return [prepare].concat(traces, [merge]);
}

// A `blender-render` command running the Photon Gather batch command on `blendfile`.
function photonGather(blendfile, args) {
    for (const arg of args) {
        if (typeof arg !== "string") {
            throw `Photon Gather: internal error, argument ${arg} is not a string`;
        }
    }
    return author.Command("blender-render", {
        exe: "{blender}",
        exeArgs: "{blenderArgs}",
        argsBefore: [],
        blendfile: blendfile,
        args: ["--command", "photon_gather"].concat(args),
    });
}

// A whole number within `range`, as its decimal digits (never "1e+06").
function intArg(value, name, range) {
    if (value === undefined || value === null || value === "") {
        throw `Photon Gather: the setting '${name}' is missing`;
    }
    const number = typeof value === "number" ? value : Number(String(value).trim());
    if (!Number.isFinite(number) || !Number.isInteger(number)) {
        throw `Photon Gather: the setting '${name}' is "${value}"; it must be a whole number`;
    }
    if (number < range[0] || number > range[1]) {
        throw `Photon Gather: the setting '${name}' is ${number.toFixed(0)}; it must be ` +
              `between ${range[0].toFixed(0)} and ${range[1].toFixed(0)}`;
    }
    return number.toFixed(0);
}

function textArg(value, name) {
    if (typeof value !== "string" || value.trim() === "") {
        throw `Photon Gather: the setting '${name}' is empty; give a path the Workers reach`;
    }
    return value.trim();
}

function fileList(text) {
    const files = String(text === undefined || text === null ? "" : text)
        .split(";").map((f) => f.trim()).filter((f) => f !== "");
    if (files.length === 0) {
        throw "Photon Gather: FILES mode needs 'blendfiles': .blend paths separated by ';'";
    }
    for (const file of files) {
        if (!file.toLowerCase().endsWith(".blend")) {
            throw `Photon Gather: '${file}' in 'blendfiles' is not a .blend file`;
        }
    }
    return files;
}
