"""The debug volume a job writes when asked (debug_volume): read back with a decoder written from
the layout in worker/formats/volume.py, it is the pipeline's own voxel body, filaments and heat."""

import json

import numpy as np

from tests import synthetic
from tests.conftest import shared_model
from worker import pipeline
from worker.formats import volume
from worker.local import skin_files
from worker.params import SkinParams

PARAMS = SkinParams(resolution=48)


def decode(data: bytes) -> dict:
    """The sections of a volume file, as the page reads them."""
    assert data[:8] == volume.MAGIC
    length = int(np.frombuffer(data, "<u4", 1, 8)[0])
    header = json.loads(data[12 : 12 + length])
    at = 12 + length
    out = {"header": header}
    cells = int(np.prod(header["shape"]))
    for name, dtype, count in (
        ("solid", np.uint8, (cells + 7) // 8),
        ("seeds", "<i2", header["solid"]),
        ("indptr", "<u4", header["solid"] + 1),
        ("bone", "<u2", header["entries"]),
        ("heat", np.uint8, header["entries"]),
    ):
        assert at % 4 == 0, name
        out[name] = np.frombuffer(data, dtype, count, at)
        at += out[name].nbytes + (-out[name].nbytes % 4)
    assert at == len(data)
    out["solid"] = np.unpackbits(out["solid"], count=cells).astype(bool).reshape(header["shape"])
    return out


def test_the_volume_is_the_pipelines_body_filaments_and_heat():
    meshes, skel = synthetic.two_legged_figure()
    asset = synthetic.as_asset(meshes, skel)
    kept = pipeline.skin(asset, PARAMS, keep_volume=True).volume
    v = decode(
        volume.encode(
            kept.solid, kept.seeds, kept.index, kept.fields, kept.grid.origin, kept.grid.voxel_size, list(skel.names)
        )
    )
    assert v["header"]["bones"] == list(skel.names)
    assert np.array_equal(v["solid"], kept.solid)
    assert np.array_equal(v["seeds"], kept.seeds[kept.solid])
    assert (v["seeds"] >= 0).sum() == (kept.seeds >= 0).sum() > 0
    heat = kept.fields[kept.index[kept.solid]].toarray()
    stored = np.zeros_like(heat)
    rows = np.repeat(np.arange(len(heat)), np.diff(v["indptr"]))
    stored[rows, v["bone"]] = v["heat"] / volume.HEAT_LEVELS
    assert np.abs(stored - heat).max() <= 0.5 / volume.HEAT_LEVELS + 1e-9
    assert v["heat"].min() > 0  # entries that round to nothing are left out


def test_a_job_writes_the_volume_only_when_asked(shared_models):
    path = shared_model(shared_models, "SimpleSkin")
    plain = skin_files((path.name, path.read_bytes()), PARAMS, "glb")
    asked = skin_files((path.name, path.read_bytes()), PARAMS.model_copy(update={"debug_volume": True}), "glb")
    assert list(plain.files) == ["glb"] and list(asked.files) == ["glb", "volume"]
    assert "volume" not in plain.formats and asked.formats == (*plain.formats, "volume")
    assert asked.fmt == "glb" and asked.files["glb"] == plain.files["glb"]
    assert decode(asked.files["volume"])["header"]["solid"] == asked.report["solid_voxels"]
