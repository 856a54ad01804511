"""`scantalk blender-addon OUT.zip`: an installable add-on zip (no Blender needed to write it)."""

from __future__ import annotations

import ast
import zipfile

from scantalk.cli import main
from scantalk.cli.blender_addon import ADDON_MODULE


def test_writes_an_installable_zip(tmp_path, capsys):
    out = tmp_path / "addon.zip"
    assert main(["blender-addon", str(out)]) == 0
    with zipfile.ZipFile(out) as zf:
        names = set(zf.namelist())
        init = zf.read(f"{ADDON_MODULE}/__init__.py").decode()
    for module in ("__init__", "operators", "panel", "preferences", "apply", "runner", "job", "meshdata"):
        assert f"{ADDON_MODULE}/{module}.py" in names
    assert not any("__pycache__" in n for n in names)
    # Blender reads bl_info from the package's __init__ without importing it
    tree = ast.parse(init)
    info = next(ast.literal_eval(n.value) for n in tree.body
                if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "bl_info")
    assert info["blender"] >= (4, 2, 0) and info["category"] == "Animation"
    assert "import bpy" not in init.split("def register")[0]  # job.py must run without Blender
    assert "wrote" in capsys.readouterr().out


def test_refuses_to_overwrite_and_non_zip(tmp_path, capsys):
    out = tmp_path / "addon.zip"
    out.write_bytes(b"x")
    assert main(["blender-addon", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["blender-addon", str(out), "--overwrite"]) == 0 and zipfile.is_zipfile(out)
    assert main(["blender-addon", str(tmp_path / "addon.tar")]) == 1
    assert ".zip" in capsys.readouterr().err


def test_job_module_reports_bad_requests(tmp_path, capsys):
    """The subprocess entry point: usage and one-line errors, never a stack trace."""
    import numpy as np

    from scantalk.integrations.blender import job

    assert job.main([]) == 2
    req = tmp_path / "req.npz"
    v = np.random.default_rng(0).normal(size=(30, 3))
    job.write_arrays(req, {"vertices": v, "faces": np.array([[0, 1, 2]]), "to_local": np.eye(4),
                           "base_local": v, "rest_local": v, "fps": 25.0, "apply_as": "NOPE",
                           "out_dir": str(tmp_path), "name": "x", "text": "hi"})
    assert job.main([str(req), str(tmp_path / "res.npz")]) == 1
    assert "apply_as must be one of" in capsys.readouterr().err
