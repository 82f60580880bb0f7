"""Blender imports an export (``blender --background``): the vertex count, the armature's
joints, one shape key per morph target (and the basis) and the motion's actions."""
from __future__ import annotations

import json
import shutil
import subprocess

from click.testing import CliRunner
from export_model import make_setup

from scanfit.stages.cli import main

# Debian's Blender 3.4 importer still spells numpy.bool, which numpy 1.24 removed.
IMPORT_SCRIPT = """
import json, sys
import numpy
if "bool" not in numpy.__dict__:
    numpy.bool = bool
import bpy
path, out = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=path)
mesh, = [o for o in bpy.data.objects if o.type == "MESH"]
armature, = [o for o in bpy.data.objects if o.type == "ARMATURE"]
keys = mesh.data.shape_keys.key_blocks if mesh.data.shape_keys else []
json.dump({"vertices": len(mesh.data.vertices), "bones": [b.name for b in armature.data.bones],
           "shape_keys": [k.name for k in keys], "actions": len(bpy.data.actions)}, open(out, "w"))
"""


def test_blender_imports_the_skinned_morphing_body(tmp_path):
    assert shutil.which("blender"), "Blender is installed by scripts/install.sh --dev"
    setup = make_setup(tmp_path)
    result = CliRunner().invoke(main, ["export", str(setup.path), "--subject", "s07", "--q", str(setup.q_path),
                                       "--out", str(tmp_path / "body.glb")])
    assert result.exit_code == 0, result.output
    n_targets = int(result.output.split(" morph targets")[0].rsplit(" ", 1)[1])
    (tmp_path / "import.py").write_text(IMPORT_SCRIPT)
    subprocess.run(["blender", "--background", "--factory-startup", "--python", str(tmp_path / "import.py"), "--",
                    str(tmp_path / "body.glb"), str(tmp_path / "out.json")], check=True, capture_output=True,
                   timeout=300)
    found = json.loads((tmp_path / "out.json").read_text())
    assert found["vertices"] == setup.model.n_vertices
    assert sorted(found["bones"]) == sorted(setup.model.skeleton.joint_names)
    assert len(found["shape_keys"]) == n_targets + 1 and n_targets > 0
    assert found["actions"] >= 1
