"""Plain meshes (.obj, .ply, .stl, .off) converted to an unskinned glTF document by trimesh."""

import io

from worker.errors import InvalidAsset

MESH_TYPES = ("obj", "ply", "stl", "off")


def to_glb(data: bytes, file_type: str) -> bytes:
    """Load a mesh file, keeping vertex order, UVs and materials, and export it as GLB bytes."""
    import trimesh  # a third of a second to import, and only plain meshes need it

    try:
        scene = trimesh.load(io.BytesIO(data), file_type=file_type, process=False, force="scene")
    except Exception as exc:  # trimesh raises many unrelated types for bad files
        raise InvalidAsset(f"could not read the {file_type.upper()} mesh: {exc}") from exc
    if not scene.geometry or all(len(getattr(g, "faces", [])) == 0 for g in scene.geometry.values()):
        raise InvalidAsset(f"the {file_type.upper()} file has no triangles")
    return scene.export(file_type="glb")
