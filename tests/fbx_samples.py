"""Small FBX files for the tests and the fuzz target: two ASCII boxes kept as text (no free tool
writes ASCII FBX), Blender-made binary files of the shared models (tests/blender_fbx.py), and a
hostile binary file put together record by record (a deflate bomb no exporter would write).
"""

import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = ROOT / ".venv-blender" / "bin" / "python"

BOX_VERTICES = "-10,0,-10,10,0,-10,10,0,10,-10,0,10,-10,100,-10,10,100,-10,10,100,10,-10,100,10"
BOX_POLYGONS = "0,1,2,-4,4,7,6,-6,0,4,5,-2,1,5,6,-3,2,6,7,-4,3,7,4,-1"
BOX_74 = f"""; FBX 7.4.0 project file
FBXHeaderExtension:  {{
\tFBXHeaderVersion: 1003
\tFBXVersion: 7400
}}
GlobalSettings:  {{
\tVersion: 1000
\tProperties70:  {{
\t\tP: "UpAxis", "int", "Integer", "",1
\t\tP: "UpAxisSign", "int", "Integer", "",1
\t\tP: "FrontAxis", "int", "Integer", "",2
\t\tP: "FrontAxisSign", "int", "Integer", "",1
\t\tP: "CoordAxis", "int", "Integer", "",0
\t\tP: "CoordAxisSign", "int", "Integer", "",1
\t\tP: "UnitScaleFactor", "double", "Number", "",1
\t}}
}}
Objects:  {{
\tGeometry: 1000, "Geometry::Body", "Mesh" {{
\t\tVertices: *24 {{
\t\t\ta: {BOX_VERTICES}
\t\t}}
\t\tPolygonVertexIndex: *24 {{
\t\t\ta: {BOX_POLYGONS}
\t\t}}
\t}}
\tModel: 2000, "Model::Body", "Mesh" {{
\t\tVersion: 232
\t}}
\tNodeAttribute: 3000, "NodeAttribute::Hip", "LimbNode" {{
\t\tTypeFlags: "Skeleton"
\t}}
\tModel: 3001, "Model::Hip", "LimbNode" {{
\t\tVersion: 232
\t\tProperties70:  {{
\t\t\tP: "Lcl Translation", "Lcl Translation", "", "A",0,20,0
\t\t}}
\t}}
\tNodeAttribute: 4000, "NodeAttribute::Chest", "LimbNode" {{
\t\tTypeFlags: "Skeleton"
\t}}
\tModel: 4001, "Model::Chest", "LimbNode" {{
\t\tVersion: 232
\t\tProperties70:  {{
\t\t\tP: "Lcl Translation", "Lcl Translation", "", "A",0,50,0
\t\t}}
\t}}
}}
Connections:  {{
\tC: "OO",2000,0
\tC: "OO",1000,2000
\tC: "OO",3001,0
\tC: "OO",3000,3001
\tC: "OO",4001,3001
\tC: "OO",4000,4001
}}
"""
"""A box 1 m tall (in centimeters, Y up) with a hip and a chest bone, as ASCII FBX 7.4."""
BOX_61 = f"""; FBX 6.1.0 project file
FBXHeaderExtension:  {{
\tFBXHeaderVersion: 1003
\tFBXVersion: 6100
}}
Objects:  {{
\tModel: "Model::Body", "Mesh" {{
\t\tVersion: 232
\t\tVertices: {BOX_VERTICES}
\t\tPolygonVertexIndex: {BOX_POLYGONS}
\t\tGeometryVersion: 124
\t}}
\tModel: "Model::Hip", "Limb" {{
\t\tVersion: 232
\t\tProperties60:  {{
\t\t\tProperty: "Lcl Translation", "Lcl Translation", "A+",0,20,0
\t\t}}
\t\tTypeFlags: "Skeleton"
\t}}
\tModel: "Model::Chest", "Limb" {{
\t\tVersion: 232
\t\tProperties60:  {{
\t\t\tProperty: "Lcl Translation", "Lcl Translation", "A+",0,50,0
\t\t}}
\t\tTypeFlags: "Skeleton"
\t}}
}}
Connections:  {{
\tConnect: "OO", "Model::Body", "Model::Scene"
\tConnect: "OO", "Model::Hip", "Model::Scene"
\tConnect: "OO", "Model::Chest", "Model::Hip"
}}
"""
"""The same box as ASCII FBX 6.1."""


def box_points() -> np.ndarray:
    """(8, 3) float64: the boxes' control points as written, in centimeters."""
    return np.array(BOX_VERTICES.split(","), dtype=float).reshape(-1, 3)


def blender_fbx(*args: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
    """Run tests/blender_fbx.py under bpy's Python (None-safe callers check BLENDER_PYTHON first)."""
    script = str(ROOT / "tests" / "blender_fbx.py")
    return subprocess.run([str(BLENDER_PYTHON), script, *args], capture_output=True, text=True, timeout=timeout_s)


def _record(name: bytes, properties: list[bytes], children: list, offset: int) -> bytes:
    """One binary FBX 7.4 node record at `offset`; `children` build theirs from their own offset."""
    head = 13 + len(name) + sum(len(p) for p in properties)
    nested, position = b"", offset + head
    for child in children:
        built = child(position)
        nested, position = nested + built, position + len(built)
    if children:
        nested += bytes(13)  # the null record that closes a nested list
    end = offset + head + len(nested)
    fields = struct.pack("<IIIB", end, len(properties), head - 13 - len(name), len(name))
    return fields + name + b"".join(properties) + nested


def deflate_bomb(doubles: int) -> bytes:
    """A binary FBX whose one mesh declares `doubles` vertex coordinates, all zero, deflated: a
    gibibyte of them takes about a megabyte. Hostile input for the reader's memory cap."""
    packer = zlib.compressobj(9)
    chunk = bytes(2**20)
    squeezed = b"".join(packer.compress(chunk) for _ in range(doubles * 8 // len(chunk))) + packer.flush()
    vertices = b"d" + struct.pack("<III", doubles, 1, len(squeezed)) + squeezed

    def text(value: bytes) -> bytes:
        return b"S" + struct.pack("<I", len(value)) + value

    header = b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", 7400)
    geometry_fields = [b"L" + struct.pack("<q", 1), text(b"Geometry::Body\x00\x01Geometry"), text(b"Mesh")]

    def geometry(offset: int) -> bytes:
        return _record(b"Geometry", geometry_fields, [lambda o: _record(b"Vertices", [vertices], [], o)], offset)

    return header + _record(b"Objects", [], [geometry], len(header)) + bytes(13)
