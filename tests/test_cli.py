import json
import subprocess
import sys

import pytest

from tests import synthetic
from tests.conftest import shared_model


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True)


def test_skin_writes_output_and_report(tmp_path, shared_models, validator):
    model = shared_model(shared_models, "RiggedSimple")
    out, report = tmp_path / "out.glb", tmp_path / "report.json"
    run = _run("skin", str(model), "-o", str(out), "--resolution", "48", "--report", str(report))
    assert run.returncode == 0, run.stderr
    assert "voxelize" in run.stderr and "diffuse" in run.stderr
    validator(out.read_bytes())
    data = json.loads(report.read_text())
    assert {"voxelize", "diffuse", "weights", "load", "write"} <= set(data["stages"])
    assert data["resolution"] == 48


def test_skin_of_a_glb_imports_nothing_it_does_not_use(tmp_path, shared_models):
    """A `heatskin skin` process pays for every import (0.5 s of CPU is most of a small file's run):
    no server, queue, HTTP client, FBX reader or plain-mesh loader for a GLB, and no scipy.spatial
    (0.05-0.09 s) for a rig with no ground or control leaves."""
    model = shared_model(shared_models, "RiggedSimple")
    script = (
        "import sys; from service.cli import main; "
        f"main(['skin', {str(model)!r}, '-o', {str(tmp_path / 'out.glb')!r}, '--resolution', '32', '-q']); "
        "print(' '.join(sorted(sys.modules)))"
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    loaded = {name.split(".")[0] for name in run.stdout.split()}
    assert not loaded & {"httpx", "redis", "rq", "fastapi", "uvicorn", "starlette", "trimesh", "ufbx", "boto3"}
    assert "scipy.spatial" not in run.stdout.split()


def test_quiet_mesh_and_skeleton_to_json(tmp_path):
    meshes, skel = synthetic.two_legged_figure()
    mesh = tmp_path / "fig.stl"
    mesh.write_bytes(meshes[0].export(file_type="stl"))
    skeleton = tmp_path / "fig.json"
    skeleton.write_text(json.dumps(synthetic.skeleton_json(skel)))
    out = tmp_path / "fig.json.out"
    run = _run("skin", str(mesh), "--skeleton", str(skeleton), "-o", str(out), "--format", "json", "-q")
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""
    parts = json.loads(out.read_text())["parts"]
    assert all(abs(sum(w) - 1) < 1e-4 for w in parts[0]["weights"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["skin", "/nonexistent.glb", "-o", "x.glb"], "No such file"),
        (["skin", __file__, "-o", "x.glb"], "not a format"),
        (["skin", "MODEL", "--resolution", "1024", "-o", "x.glb"], "resolution"),
        (["skin", "MODEL", "--max-influences", "9", "-o", "x.glb"], "max_influences"),
        (["skin", "MODEL", "-o", "x.usdz"], "output format must be one of glb, fbx, json, smd"),
    ],
)
def test_bad_input_exits_nonzero_with_one_line(args, message, shared_models, tmp_path):
    model = shared_model(shared_models, "SimpleSkin")
    run = _run(*[str(model) if a == "MODEL" else (str(tmp_path / a) if a in ("x.glb", "x.fbx") else a) for a in args])
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("heatskin: error:")


def test_mesh_without_skeleton_says_so(tmp_path):
    mesh = tmp_path / "lonely.obj"
    mesh.write_text(synthetic.capsule((0, 0, 0), (0, 0, 1), 0.2).export(file_type="obj"))
    run = _run("skin", str(mesh), "-o", str(tmp_path / "x.glb"))
    assert run.returncode == 2 and "no skeleton" in run.stderr


def test_every_skin_parameter_is_a_flag_of_skin_and_submit():
    from service.cli import _params, build_parser
    from worker.params import SkinParams

    parser = build_parser()
    flags = ["--bone-sharpness", "*Finger*=8, head=2", "--exclude-bones", "ik.L,ik.R", "--rigid-parts", "off"]
    flags += ["--tolerance", "0.01", "--resolution", "64"]
    for command in ("skin", "submit"):
        args = parser.parse_args([command, "x.glb", *flags])
        params = _params(args)
        assert params.bone_sharpness == {"*Finger*": 8.0, "head": 2.0} and params.exclude_bones == ["ik.L", "ik.R"]
        assert (params.rigid_parts, params.tolerance, params.resolution) == ("off", 0.01, 64)
        assert _params(parser.parse_args([command, "x.glb"])) == SkinParams()
    bad = _run("skin", "x.glb", "--bone-sharpness", "head:2")
    assert bad.returncode == 2 and "NAME=VALUE" in bad.stderr
