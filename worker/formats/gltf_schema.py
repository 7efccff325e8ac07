"""The part of a glTF document's JSON that Heatskin reads, checked before anything is read from it.

Every field the reader or writer touches is typed here (indices are non-negative integers,
transforms finite numbers of the right length) and every reference between objects is checked
against the array it points into. Fields Heatskin does not read are left alone (``extra``), so
extensions and extras pass through to the output untouched.
"""

from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from worker.errors import InvalidAsset, first_error

Index = Annotated[int, Field(ge=0)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
COMPONENT_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
"""glTF componentType -> the numpy type of one component."""
ELEMENT_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
"""glTF accessor type -> components per element."""
COMPONENT_TYPES = tuple(COMPONENT_DTYPES)
ELEMENT_TYPES = tuple(ELEMENT_WIDTHS)


def element_bytes(accessor: dict[str, Any]) -> int:
    """Bytes of one element of a (validated) accessor: its width times its component's size."""
    return ELEMENT_WIDTHS[accessor["type"]] * np.dtype(COMPONENT_DTYPES[accessor["componentType"]]).itemsize


class _Object(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)
    _field_names: ClassVar[frozenset[str]] = frozenset()
    """The model's fields, kept per class: `model_fields` is a slow descriptor, and a large
    document runs this validator on thousands of objects (a third of the Soldier's check)."""

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        cls._field_names = frozenset(cls.model_fields)

    @model_validator(mode="before")
    @classmethod
    def _no_nulls(cls, value: Any) -> Any:
        """glTF leaves an optional property out; a null in its place is malformed."""
        if isinstance(value, dict):
            for name in cls._field_names.intersection(value):
                if value[name] is None:
                    raise ValueError(f"{name} is null; leave an optional property out instead")
        return value


class Asset(_Object):
    version: str


class Buffer(_Object):
    uri: str | None = None
    byteLength: Index


class BufferView(_Object):
    buffer: Index
    byteOffset: Index = 0
    byteLength: Index
    byteStride: Annotated[int, Field(ge=4, le=252)] | None = None


class SparseIndices(_Object):
    bufferView: Index
    byteOffset: Index = 0
    componentType: Literal[5121, 5123, 5125]


class SparseValues(_Object):
    bufferView: Index
    byteOffset: Index = 0


class Sparse(_Object):
    count: Annotated[int, Field(ge=1)]
    indices: SparseIndices
    values: SparseValues


class Accessor(_Object):
    bufferView: Index | None = None
    byteOffset: Index = 0
    componentType: Literal[COMPONENT_TYPES]
    normalized: bool = False
    count: Index
    type: Literal[ELEMENT_TYPES]
    sparse: Sparse | None = None


class Node(_Object):
    name: str | None = None
    children: list[Index] = Field(default_factory=list)
    mesh: Index | None = None
    skin: Index | None = None
    matrix: Annotated[list[Finite], Field(min_length=16, max_length=16)] | None = None
    rotation: Annotated[list[Finite], Field(min_length=4, max_length=4)] | None = None
    scale: Annotated[list[Finite], Field(min_length=3, max_length=3)] | None = None
    translation: Annotated[list[Finite], Field(min_length=3, max_length=3)] | None = None

    @field_validator("rotation")
    @classmethod
    def _a_rotation(cls, value: list[float] | None) -> list[float] | None:
        """A quaternion of length 0 is no rotation at all."""
        if value is not None and not any(value):
            raise ValueError(f"rotation {value} is no quaternion: its length must be above 0")
        return value


class Primitive(_Object):
    attributes: dict[str, Index]
    indices: Index | None = None
    mode: Annotated[int, Field(ge=0, le=6)] = 4
    targets: list[dict[str, Index]] = Field(default_factory=list)


class Mesh(_Object):
    name: str | None = None
    primitives: list[Primitive] = Field(default_factory=list)


class Skin(_Object):
    joints: Annotated[list[Index], Field(min_length=1)]
    inverseBindMatrices: Index | None = None
    skeleton: Index | None = None


class ChannelTarget(_Object):
    node: Index | None = None
    path: str


class Channel(_Object):
    sampler: Index
    target: ChannelTarget


class Sampler(_Object):
    input: Index
    output: Index
    interpolation: str = "LINEAR"


class Animation(_Object):
    channels: list[Channel]
    samplers: list[Sampler]


class Image(_Object):
    uri: str | None = None
    bufferView: Index | None = None
    mimeType: str | None = None


class Scene(_Object):
    nodes: list[Index] = Field(default_factory=list)


class Document(_Object):
    asset: Asset
    extensionsUsed: list[str] = Field(default_factory=list)  # sorted with the writer's own names
    extensionsRequired: list[str] = Field(default_factory=list)
    buffers: list[Buffer] = Field(default_factory=list)
    bufferViews: list[BufferView] = Field(default_factory=list)
    accessors: list[Accessor] = Field(default_factory=list)
    nodes: list[Node] = Field(default_factory=list)
    meshes: list[Mesh] = Field(default_factory=list)
    skins: list[Skin] = Field(default_factory=list)
    animations: list[Animation] = Field(default_factory=list)
    images: list[Image] = Field(default_factory=list)
    scenes: list[Scene] = Field(default_factory=list)
    scene: Index | None = None

    @model_validator(mode="after")
    def _references_resolve(self) -> "Document":
        for where, index, array in self._references():
            if index is not None and index >= len(getattr(self, array)):
                raise ValueError(f"{where} refers to {array}[{index}], but there are {len(getattr(self, array))}")
        return self

    def _references(self) -> list[tuple[str, int | None, str]]:
        """(where, index, the array it points into) for every reference between objects."""
        refs: list[tuple[str, int | None, str]] = [("scene", self.scene, "scenes")]
        refs += [(f"bufferViews[{i}].buffer", v.buffer, "buffers") for i, v in enumerate(self.bufferViews)]
        for i, a in enumerate(self.accessors):
            refs.append((f"accessors[{i}].bufferView", a.bufferView, "bufferViews"))
            if a.sparse is not None:
                refs.append((f"accessors[{i}].sparse.indices", a.sparse.indices.bufferView, "bufferViews"))
                refs.append((f"accessors[{i}].sparse.values", a.sparse.values.bufferView, "bufferViews"))
        for i, n in enumerate(self.nodes):
            refs += [(f"nodes[{i}].mesh", n.mesh, "meshes"), (f"nodes[{i}].skin", n.skin, "skins")]
            refs += [(f"nodes[{i}].children", c, "nodes") for c in n.children]
        for m, mesh in enumerate(self.meshes):
            for p, primitive in enumerate(mesh.primitives):
                where = f"meshes[{m}].primitives[{p}]"
                refs += [(f"{where}.attributes.{k}", v, "accessors") for k, v in primitive.attributes.items()]
                refs.append((f"{where}.indices", primitive.indices, "accessors"))
                refs += [(f"{where}.targets", v, "accessors") for t in primitive.targets for v in t.values()]
        for s, skin in enumerate(self.skins):
            refs += [(f"skins[{s}].joints", j, "nodes") for j in skin.joints]
            refs += [(f"skins[{s}].inverseBindMatrices", skin.inverseBindMatrices, "accessors")]
            refs += [(f"skins[{s}].skeleton", skin.skeleton, "nodes")]
        for a, animation in enumerate(self.animations):
            for c, channel in enumerate(animation.channels):
                where = f"animations[{a}].channels[{c}]"
                if channel.sampler >= len(animation.samplers):
                    raise ValueError(f"{where} refers to sampler {channel.sampler}, which does not exist")
                refs.append((f"{where}.target.node", channel.target.node, "nodes"))
            for s, sampler in enumerate(animation.samplers):
                refs.append((f"animations[{a}].samplers[{s}].input", sampler.input, "accessors"))
                refs.append((f"animations[{a}].samplers[{s}].output", sampler.output, "accessors"))
        refs += [(f"images[{i}].bufferView", image.bufferView, "bufferViews") for i, image in enumerate(self.images)]
        refs += [(f"scenes[{i}].nodes", n, "nodes") for i, scene in enumerate(self.scenes) for n in scene.nodes]
        return refs


def check(doc: Any) -> Document:
    """The document's structure, typed; raises InvalidAsset naming the first field that is wrong."""
    if not isinstance(doc, dict):
        raise InvalidAsset("not a glTF document: its JSON is not an object")
    try:
        return Document.model_validate(doc)
    except ValidationError as exc:
        raise InvalidAsset(f"the glTF is malformed at {first_error(exc, root='glTF')}") from exc
