"""Synthetic characters for tests: capsule figures with a JSON-style skeleton."""

import numpy as np
import trimesh

from worker.asset import Asset, MeshPart, Skeleton
from worker.formats import gltf


def skeleton(joints: list[tuple[str, int, tuple[float, float, float]]], deform: list[bool] | None = None) -> Skeleton:
    """(name, parent index, head) triples -> Skeleton with translation-only bind matrices."""
    bind = np.tile(np.eye(4), (len(joints), 1, 1))
    bind[:, :3, 3] = [head for _, _, head in joints]
    return Skeleton(
        names=tuple(name for name, _, _ in joints),
        parents=np.array([parent for _, parent, _ in joints], dtype=np.int64),
        bind=bind,
        deform=np.array(deform if deform is not None else [True] * len(joints)),
    )


def capsule(a: tuple[float, float, float], b: tuple[float, float, float], radius: float) -> trimesh.Trimesh:
    """A closed capsule from a to b."""
    a_, b_ = np.asarray(a, float), np.asarray(b, float)
    axis = b_ - a_
    mesh = trimesh.creation.capsule(height=float(np.linalg.norm(axis)), radius=radius, count=[16, 16])
    mesh = mesh.subdivide_to_size(radius / 2)
    mesh.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], axis / np.linalg.norm(axis)))
    mesh.apply_translation((a_ + b_) / 2)
    return mesh


def two_legged_figure(gap: float = 0.08, scale: float = 1.0) -> tuple[list[trimesh.Trimesh], Skeleton]:
    """A 2-unit-tall biped whose legs are `gap` apart (before `scale`): torso, head, two legs.

    Joints: hips, spine, head, and for each side upleg, leg, foot.
    """
    leg_radius = 0.12
    x = leg_radius + gap / 2
    parts = [
        capsule((0, 0, 1.0), (0, 0, 1.45), 0.25),
        capsule((0, 0, 1.85), (0, 0, 1.95), 0.15),
        capsule((x, 0, 0.05), (x, 0, 1.0), leg_radius),
        capsule((-x, 0, 0.05), (-x, 0, 1.0), leg_radius),
    ]
    joints = [
        ("hips", -1, (0, 0, 1.0)),
        ("spine", 0, (0, 0, 1.3)),
        ("head", 1, (0, 0, 1.72)),
        ("head_end", 2, (0, 0, 2.05)),
        ("upleg.L", 0, (x, 0, 0.95)),
        ("leg.L", 4, (x, 0, 0.5)),
        ("foot.L", 5, (x, 0, 0.1)),
        ("upleg.R", 0, (-x, 0, 0.95)),
        ("leg.R", 7, (-x, 0, 0.5)),
        ("foot.R", 8, (-x, 0, 0.1)),
    ]
    deform = [name != "head_end" for name, _, _ in joints]
    for mesh in parts:
        mesh.apply_scale(scale)
    joints = [(n, p, tuple(scale * np.asarray(h))) for n, p, h in joints]
    return parts, skeleton(joints, deform)


def robot() -> tuple[list[trimesh.Trimesh], Skeleton]:
    """A 1.7-unit-tall robot whose body bone is a hub near the bottom of its torso, as game robots
    are rigged: its children are a head bone up the torso, a gun on top and two legs to the sides.

    Joints: Body, Head, Gun, Leg.L, Leg.R, each child with an end site (``*_end``).
    """
    parts = [
        capsule((0, 0, 0.5), (0, 0, 1.1), 0.3),
        capsule((0, 0, 1.45), (0, 0, 1.7), 0.06),
        capsule((0.45, 0, 0.6), (0.6, 0, 0.05), 0.08),
        capsule((-0.45, 0, 0.6), (-0.6, 0, 0.05), 0.08),
    ]
    joints = [
        ("Body", -1, (0, -0.06, 0.55)),
        ("Head", 0, (0, 0, 0.56)),
        ("Head_end", 1, (0, 0, 1.05)),
        ("Gun", 0, (0, 0, 1.45)),
        ("Gun_end", 3, (0, 0, 1.7)),
        ("Leg.L", 0, (0.45, 0, 0.6)),
        ("Leg.L_end", 5, (0.6, 0, 0.05)),
        ("Leg.R", 0, (-0.45, 0, 0.6)),
        ("Leg.R_end", 7, (-0.6, 0, 0.05)),
    ]
    return parts, skeleton(joints, [not name.endswith("_end") for name, _, _ in joints])


def as_asset(meshes: list[trimesh.Trimesh], skel: Skeleton, object_names: tuple[str, ...] = ()) -> Asset:
    """An in-memory Asset of the meshes (one part each), each part of the object named alongside it."""
    parts = tuple(
        MeshPart(
            vertices=np.asarray(m.vertices, float),
            faces=np.asarray(m.faces, np.int64),
            name=f"part{i}",
            object_name=object_names[i] if object_names else "",
        )
        for i, m in enumerate(meshes)
    )
    return Asset(parts=parts, skeleton=skel, kind="gltf")


def skeleton_json(skel: Skeleton) -> dict:
    """The Skeleton in Heatskin's JSON skeleton format."""
    return {
        "joints": [
            {
                "name": name,
                "parent": None if skel.parents[j] < 0 else skel.names[skel.parents[j]],
                "head": [float(v) for v in skel.heads[j]],
                "deform": bool(skel.deform[j]),
            }
            for j, name in enumerate(skel.names)
        ]
    }


def glb_with_overlong_accessor(data: bytes) -> bytes:
    """The GLB with its accessor 1 claiming far more elements than its buffer holds."""
    document = gltf.load_document(data)
    document.json["accessors"][1]["count"] = 10_000
    return gltf.pack_glb(document)
