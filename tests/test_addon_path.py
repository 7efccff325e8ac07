"""The Blender add-on's path against the direct .glb path on the shared models: Blender imports
each .glb, the add-on's own exchange code builds its PLY and skeleton JSON (tests/blender_payload.py),
and the engine skins both. Strongest-bone agreement with the artist's weights must be within
ADDON_AGREEMENT_GAP of the .glb path's."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from bench.models import MODELS_DIR, artist_weights, densify, scored_vertices
from bench.quality import strongest_bone_agrees
from worker import formats
from worker.formats import gltf
from worker.local import skin_files
from worker.params import SkinParams

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = ROOT / ".venv-blender" / "bin" / "python"
ADDON_AGREEMENT_GAP = 0.02
"""Issue 12's bound on strongest-bone agreement (a share of vertices) between the two paths."""
RESOLUTIONS = (60, 64, 68)
"""Grid placements whose median agreement is compared: one placement moves a model by 0.02 alone."""
INTERNAL_ONLY = "internal testing only"
"""How SOURCES.md marks a model that may be tested but not copied anywhere (the Mixamo Soldier)."""


def _open_models() -> list[Path]:
    """The shared .glb files, less those SOURCES.md lists for internal testing only."""
    internal = {
        line.split("|")[1].strip()
        for line in (MODELS_DIR / "SOURCES.md").read_text().splitlines()
        if line.startswith("|") and INTERNAL_ONLY in line
    }
    return [p for p in sorted(MODELS_DIR.glob("*.glb")) if p.name not in internal]


@pytest.fixture(scope="session")
def addon_payloads(tmp_path_factory) -> Path:
    """Each open shared model as the add-on sends it, exported once per session."""
    if not BLENDER_PYTHON.exists():
        pytest.skip("bpy is not installed in .venv-blender (scripts/test installs it)")
    out = tmp_path_factory.mktemp("addon-payloads")
    run = subprocess.run(
        [str(BLENDER_PYTHON), str(ROOT / "tests" / "blender_payload.py"), str(out), *map(str, _open_models())],
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin:/bin"},
        timeout=300,
    )
    assert run.returncode == 0, (run.stdout[-3000:], run.stderr[-2000:])
    return out


def _agreement(ours: np.ndarray, truth: np.ndarray) -> float:
    scored = scored_vertices(truth)
    return float(strongest_bone_agrees(ours[scored], truth[scored]).mean())


def _glb_agreement(model: Path, params: SkinParams) -> float:
    data = model.read_bytes()
    asset = gltf.read(data)
    out = skin_files((model.name, data), params)
    ours = np.concatenate([densify(w, len(asset.skeleton)) for w in out.weights])
    return _agreement(ours, np.concatenate(artist_weights(asset)))


def _payload_agreement(folder: Path, stem: str, params: SkinParams) -> float:
    """The artist's weights came through Blender's vertex groups, columns in its bone order."""
    mesh = ("blender.ply", (folder / f"{stem}.ply").read_bytes())
    skeleton = ("armature.json", (folder / f"{stem}.json").read_bytes())
    names = list(formats.read_asset(*mesh, skeleton_file=skeleton).skeleton.names)
    out = skin_files(mesh, params, skeleton=skeleton)
    with np.load(folder / f"{stem}.npz") as saved:
        truth, bones = saved["artist"].astype(np.float64), list(saved["bones"])
    ours = np.concatenate([densify(w, len(names)) for w in out.weights])
    return _agreement(ours[:, [names.index(b) for b in bones]], truth)


KNOWN_GAPS: dict[str, str] = {}
"""Models whose gap is over ADDON_AGREEMENT_GAP, and why (see README, Blender): strict, so a fix shows."""


def _cases() -> list:
    return [
        pytest.param(p, id=p.stem, marks=[pytest.mark.xfail(strict=True, reason=KNOWN_GAPS[p.stem])])
        if p.stem in KNOWN_GAPS
        else pytest.param(p, id=p.stem)
        for p in _open_models()
    ]


@pytest.mark.blender
@pytest.mark.parametrize("model", _cases())
def test_the_addon_path_agrees_with_the_artist_as_well_as_the_glb_path(addon_payloads, model):
    skeleton = json.loads((addon_payloads / f"{model.stem}.json").read_text())
    assert all("tail" in joint for joint in skeleton["joints"])  # the tails Blender's importer made up
    glb, addon = [], []
    for resolution in RESOLUTIONS:
        params = SkinParams(resolution=resolution)
        glb.append(_glb_agreement(model, params))
        addon.append(_payload_agreement(addon_payloads, model.stem, params))
    assert abs(np.median(glb) - np.median(addon)) <= ADDON_AGREEMENT_GAP, (glb, addon)
