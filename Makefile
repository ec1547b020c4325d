# Developer and CI entry points. `make test` is the README's test command.
#   make deps   Debian packages for headless EGL OpenGL and the bpy module (root only)
#   make venv   .venv from requirements.txt (re-made only when requirements.txt changes)
#   make test   the whole test suite
#   make demo   bake the bundled Cornell box and render a preview into out/demo/
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.requirements-installed

.PHONY: deps venv test demo node-deps

deps:
	bash .ci/install-deps

venv: $(STAMP)

# The stamp records that requirements.txt was installed; pip runs again only when the
# file is newer than the stamp (or the venv is gone).
$(STAMP): requirements.txt
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -r requirements.txt
	touch $(STAMP)

# The glTF validator (tests/test_gltf.py) from tools/gltf_validator's lock file, where npm
# exists (the test says it is skipped otherwise).
node-deps:
	if command -v npm >/dev/null; then npm ci --prefix tools/gltf_validator --no-audit --no-fund; fi

test: deps venv node-deps
	$(VPY) -m pytest tests -q

# Built only where missing: the .blend is committed, so an existing file is used as it is
# (delete it to rebuild after changing tools/devkit/scenes.py).
demo/cornell_box.blend: | deps venv
	$(VPY) demo/make_cornell_box.py $@

demo: deps venv | demo/cornell_box.blend
	$(VPY) batch.py demo/cornell_box.blend bake --photons 2000000 --output out/demo
	$(VPY) demo/render_preview.py out/demo/cornell_box_baked.blend out/demo/preview.png

# The installable extension zips: downloads the pinned wheels of blender_manifest.toml into
# wheels/, builds dist/photon_gather-VERSION-{linux_x64,windows_x64,macos_arm64,macos_x64}.zip
# and dist/photon_gather-VERSION.zip (all platforms), validated with Blender's extension tool.
.PHONY: extension
extension: venv
	$(VPY) tools/build_extension.py

# The README's stability table, regenerated from the stability tests' own records.
.PHONY: stability-table
stability-table: deps venv
	rm -f build/stability.jsonl
	$(VPY) -m pytest tests -q -k stability
	$(VPY) tools/stability_table.py --readme README.md
