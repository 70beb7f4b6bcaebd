"""JSON Schemas and message builders for what sphgraph logs to MCAP.

``POINTCLOUD_SCHEMA`` and ``SCENEUPDATE_SCHEMA`` follow Foxglove's documented JSON-encoding
schemas for ``foxglove.PointCloud`` and ``foxglove.SceneUpdate`` (the generated files
``schemas/jsonschema/PointCloud.json`` and ``SceneUpdate.json`` of Foxglove's schema
repository): same titles, properties, nesting, enums and ``required`` lists.  The optional
``message_id`` / ``lineage`` properties that newer Foxglove releases append are left out: the
latter is an external ``$ref`` that cannot resolve inside an MCAP schema record, and neither is
needed to display the data.

In JSON encoding, ``bytes`` fields are base64 strings and times are ``{"sec", "nsec"}``.
Channels using these schemas must be registered with exactly the schema names
``"foxglove.PointCloud"`` / ``"foxglove.SceneUpdate"`` for Foxglove to recognise them.
"""
# Over 400 lines: the literal JSON Schemas of every message type logged (Foxglove's and
# sphgraph's), kept in one file so that each schema has one home beside its encoder.
from __future__ import annotations

import base64
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "POINTCLOUD_SCHEMA_NAME",
    "SCENEUPDATE_SCHEMA_NAME",
    "POINTCLOUD_SCHEMA",
    "SCENEUPDATE_SCHEMA",
    "NUMERIC_TYPES",
    "FLOAT32",
    "FLOAT64",
    "pointcloud_message",
    "decode_pointcloud",
    "scene_update_spheres",
    "scene_update_of_spheres",
    "sphere_primitives",
    "scene_update_triangles",
    "scalar_series_schema",
    "time_to_foxglove",
]

POINTCLOUD_SCHEMA_NAME = "foxglove.PointCloud"
SCENEUPDATE_SCHEMA_NAME = "foxglove.SceneUpdate"

# foxglove.NumericType (PackedElementField.type): name -> value, in Foxglove's order.
NUMERIC_TYPES: dict[str, int] = {
    "UNKNOWN": 0,
    "UINT8": 1,
    "INT8": 2,
    "UINT16": 3,
    "INT16": 4,
    "UINT32": 5,
    "INT32": 6,
    "FLOAT32": 7,
    "FLOAT64": 8,
}
FLOAT32 = NUMERIC_TYPES["FLOAT32"]
FLOAT64 = NUMERIC_TYPES["FLOAT64"]

_NUMERIC_DESCRIPTIONS = {
    "UNKNOWN": "Unknown numeric type",
    "UINT8": "Unsigned 8-bit integer",
    "INT8": "Signed 8-bit integer",
    "UINT16": "Unsigned 16-bit integer",
    "INT16": "Signed 16-bit integer",
    "UINT32": "Unsigned 32-bit integer",
    "INT32": "Signed 32-bit integer",
    "FLOAT32": "32-bit floating-point number",
    "FLOAT64": "64-bit floating-point number",
}

# Little-endian numpy dtypes for the NumericType values (UNKNOWN has none).
_NUMPY_DTYPES: dict[int, np.dtype] = {
    1: np.dtype("u1"),
    2: np.dtype("i1"),
    3: np.dtype("<u2"),
    4: np.dtype("<i2"),
    5: np.dtype("<u4"),
    6: np.dtype("<i4"),
    7: np.dtype("<f4"),
    8: np.dtype("<f8"),
}


# --------------------------------------------------------------------------------------------
# Building blocks of Foxglove's generated JSON schemas (each returns a fresh dict).


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _time(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "description": description,
    }


def _duration(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "duration",
        "properties": {
            "sec": {"type": "integer"},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "description": description,
    }


def _components(title: str, description: str, axes: str, what: str) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {axis: _number(f"{axis} {what}") for axis in axes},
        "required": list(axes),
    }


def _vector3(description: str) -> dict[str, Any]:
    return _components("foxglove.Vector3", description, "xyz", "coordinate length")


def _point3(description: str) -> dict[str, Any]:
    return _components("foxglove.Point3", description, "xyz", "coordinate position")


def _quaternion(description: str) -> dict[str, Any]:
    return _components("foxglove.Quaternion", description, "xyzw", "value")


def _pose(description: str) -> dict[str, Any]:
    return {
        "title": "foxglove.Pose",
        "description": description,
        "type": "object",
        "properties": {
            "position": _vector3("Point denoting position in 3D space"),
            "orientation": _quaternion("Quaternion denoting orientation in 3D space"),
        },
        "required": ["position", "orientation"],
    }


def _color(description: str) -> dict[str, Any]:
    return {
        "title": "foxglove.Color",
        "description": description,
        "type": "object",
        "properties": {
            "r": _number("Red value between 0 and 1"),
            "g": _number("Green value between 0 and 1"),
            "b": _number("Blue value between 0 and 1"),
            "a": _number("Alpha value between 0 and 1"),
        },
        "required": ["r", "g", "b", "a"],
    }


def _array(items: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": description}


def _enum(title: str, description: str, values: Sequence[tuple[str, int, str]]) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "oneOf": [{"title": name, "const": value, "description": desc} for name, value, desc in values],
    }


def _packed_element_field() -> dict[str, Any]:
    return {
        "title": "foxglove.PackedElementField",
        "description": "A field present within each element in a byte array of packed elements.",
        "type": "object",
        "properties": {
            "name": {"type": "string", "description": "Name of the field"},
            "offset": {
                "type": "integer",
                "minimum": 0,
                "description": "Byte offset from start of data buffer",
            },
            "type": _enum(
                "foxglove.NumericType",
                "Type of data in the field. Integers are stored using little-endian byte order.",
                [(name, value, _NUMERIC_DESCRIPTIONS[name]) for name, value in NUMERIC_TYPES.items()],
            ),
        },
        "required": ["name", "offset", "type"],
    }


def _indices() -> dict[str, Any]:
    return _array(
        {"type": "integer", "minimum": 0},
        "Indices into the `points` and `colors` attribute arrays, which can be used to avoid "
        "duplicating attribute data.\n\nIf omitted or empty, indexing will not be used. This "
        "default behavior is equivalent to specifying [0, 1, ..., N-1] for the indices (where N "
        "is the number of `points` provided).",
    )


def _object(title: str, description: str, properties: dict[str, Any], comment: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {"title": title, "description": description}
    if comment:
        out["$comment"] = "Generated by https://github.com/foxglove/foxglove-sdk"
    out["type"] = "object"
    out["properties"] = properties
    out["required"] = list(properties)
    return out


def _build_pointcloud_schema() -> dict[str, Any]:
    return _object(
        POINTCLOUD_SCHEMA_NAME,
        "A collection of N-dimensional points, which may contain additional fields with "
        "information like normals, intensity, etc.",
        {
            "timestamp": _time("Timestamp of point cloud"),
            "frame_id": {"type": "string", "description": "Frame of reference"},
            "pose": _pose("The origin of the point cloud relative to the frame of reference"),
            "point_stride": {
                "type": "integer",
                "minimum": 0,
                "description": "Number of bytes between points in the `data`",
            },
            "fields": _array(
                _packed_element_field(),
                "Fields in `data`. At least 2 coordinate fields from `x`, `y`, and `z` are "
                "required for each point's position; `red`, `green`, `blue`, and `alpha` are "
                "optional for customizing each point's color.",
            ),
            "data": {
                "type": "string",
                "contentEncoding": "base64",
                "description": "Point data, interpreted using `fields`",
            },
        },
        comment=True,
    )


def _build_sceneupdate_schema() -> dict[str, Any]:
    deletion = _object(
        "foxglove.SceneEntityDeletion",
        "Command to remove previously published entities",
        {
            "timestamp": _time(
                "Timestamp of the deletion. Only matching entities earlier than this timestamp "
                "will be deleted."
            ),
            "type": _enum(
                "foxglove.SceneEntityDeletionType",
                "Type of deletion action to perform",
                [
                    ("MATCHING_ID", 0, "Delete the existing entity on the same topic that has the provided `id`"),
                    ("ALL", 1, "Delete all existing entities on the same topic"),
                ],
            ),
            "id": {"type": "string", "description": "Identifier which must match if `type` is `MATCHING_ID`."},
        },
    )
    arrow = _object(
        "foxglove.ArrowPrimitive",
        "A primitive representing an arrow",
        {
            "pose": _pose(
                "Position of the arrow's tail and orientation of the arrow. Identity orientation "
                "means the arrow points in the +x direction."
            ),
            "shaft_length": _number("Length of the arrow shaft"),
            "shaft_diameter": _number("Diameter of the arrow shaft"),
            "head_length": _number("Length of the arrow head"),
            "head_diameter": _number("Diameter of the arrow head"),
            "color": _color("Color of the arrow"),
        },
    )
    cube = _object(
        "foxglove.CubePrimitive",
        "A primitive representing a cube or rectangular prism",
        {
            "pose": _pose("Position of the center of the cube and orientation of the cube"),
            "size": _vector3("Size of the cube along each axis"),
            "color": _color("Color of the cube"),
        },
    )
    sphere = _object(
        "foxglove.SpherePrimitive",
        "A primitive representing a sphere or ellipsoid",
        {
            "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
            "size": _vector3("Size (diameter) of the sphere along each axis"),
            "color": _color("Color of the sphere"),
        },
    )
    cylinder = _object(
        "foxglove.CylinderPrimitive",
        "A primitive representing a cylinder, elliptic cylinder, or truncated cone",
        {
            "pose": _pose(
                "Position of the center of the cylinder and orientation of the cylinder. The flat "
                "face(s) are perpendicular to the z-axis."
            ),
            "size": _vector3("Size of the cylinder's bounding box"),
            "bottom_scale": _number(
                "0-1, ratio of the diameter of the cylinder's bottom face (min z) to the bottom of "
                "the bounding box"
            ),
            "top_scale": _number(
                "0-1, ratio of the diameter of the cylinder's top face (max z) to the top of the "
                "bounding box"
            ),
            "color": _color("Color of the cylinder"),
        },
    )
    line = _object(
        "foxglove.LinePrimitive",
        "A primitive representing a series of points connected by lines",
        {
            "type": _enum(
                "foxglove.LineType",
                "Drawing primitive to use for lines",
                [
                    ("LINE_STRIP", 0, "Connected line segments: 0-1, 1-2, ..., (n-1)-n"),
                    ("LINE_LOOP", 1, "Closed polygon: 0-1, 1-2, ..., (n-1)-n, n-0"),
                    ("LINE_LIST", 2, "Individual line segments: 0-1, 2-3, 4-5, ..."),
                ],
            ),
            "pose": _pose("Origin of lines relative to reference frame"),
            "thickness": _number("Line thickness"),
            "scale_invariant": {
                "type": "boolean",
                "description": "Indicates whether `thickness` is a fixed size in screen pixels "
                "(true), or specified in world coordinates and scales with distance from the "
                "camera (false)",
            },
            "points": _array(_point3("A point representing a position in 3D space"), "Points along the line"),
            "color": _color("Solid color to use for the whole line. Ignored if `colors` is non-empty."),
            "colors": _array(
                _color("A color in RGBA format"),
                "Per-point colors (if non-empty, must have the same length as `points`).",
            ),
            "indices": _indices(),
        },
    )
    triangles = _object(
        "foxglove.TriangleListPrimitive",
        "A primitive representing a set of triangles or a surface tiled by triangles",
        {
            "pose": _pose("Origin of triangles relative to reference frame"),
            "points": _array(
                _point3("A point representing a position in 3D space"),
                "Vertices to use for triangles, interpreted as a list of triples (0-1-2, 3-4-5, ...)",
            ),
            "color": _color("Solid color to use for the whole shape. Ignored if `colors` is non-empty."),
            "colors": _array(
                _color("A color in RGBA format"),
                "Per-vertex colors (if specified, must have the same length as `points`).",
            ),
            "indices": _indices(),
        },
    )
    text = _object(
        "foxglove.TextPrimitive",
        "A primitive representing a text label",
        {
            "pose": _pose(
                "Position of the center of the text box and orientation of the text. Identity "
                "orientation means the text is oriented in the xy-plane and flows from -x to +x."
            ),
            "billboard": {
                "type": "boolean",
                "description": "Whether the text should respect `pose.orientation` (false) or "
                "always face the camera (true)",
            },
            "font_size": _number("Font size (height of one line of text)"),
            "scale_invariant": {
                "type": "boolean",
                "description": "Indicates whether `font_size` is a fixed size in screen pixels "
                "(true), or specified in world coordinates and scales with distance from the "
                "camera (false)",
            },
            "color": _color("Color of the text"),
            "text": {"type": "string", "description": "Text"},
        },
    )
    model = _object(
        "foxglove.ModelPrimitive",
        "A primitive representing a 3D model file loaded from an external URL or embedded data",
        {
            "pose": _pose("Origin of model relative to reference frame"),
            "scale": _vector3("Scale factor to apply to the model along each axis"),
            "color": _color("Solid color to use for the whole model if `override_color` is true."),
            "override_color": {
                "type": "boolean",
                "description": "Whether to use the color specified in `color` instead of any "
                "materials embedded in the original model.",
            },
            "url": {
                "type": "string",
                "description": "URL pointing to model file. One of `url` or `data` should be non-empty.",
            },
            "media_type": {
                "type": "string",
                "description": "[Media type](https://developer.mozilla.org/en-US/docs/Web/HTTP/"
                "Basics_of_HTTP/MIME_types) of embedded model (e.g. `model/gltf-binary`). Required "
                "if `data` is provided instead of `url`. Overrides the inferred media type if `url` "
                "is provided.",
            },
            "data": {
                "type": "string",
                "contentEncoding": "base64",
                "description": "Embedded model. One of `url` or `data` should be non-empty. If "
                "`data` is non-empty, `media_type` must be set to indicate the type of the data.",
            },
        },
    )
    key_value = _object(
        "foxglove.KeyValuePair",
        "A key with its associated value",
        {
            "key": {"type": "string", "description": "Key"},
            "value": {"type": "string", "description": "Value"},
        },
    )
    entity = _object(
        "foxglove.SceneEntity",
        "A visual element in a 3D scene. An entity may be composed of multiple primitives which "
        "all share the same frame of reference.",
        {
            "timestamp": _time("Timestamp of the entity"),
            "frame_id": {"type": "string", "description": "Frame of reference"},
            "id": {
                "type": "string",
                "description": "Identifier for the entity. A entity will replace any prior entity "
                "on the same topic with the same `id`.",
            },
            "lifetime": _duration(
                "Length of time (relative to `timestamp`) after which the entity should be "
                "automatically removed. Zero value indicates the entity should remain visible "
                "until it is replaced or deleted."
            ),
            "frame_locked": {
                "type": "boolean",
                "description": "Whether the entity should keep its location in the fixed frame "
                "(false) or follow the frame specified in `frame_id` as it moves relative to the "
                "fixed frame (true)",
            },
            "metadata": _array(
                key_value,
                "Additional user-provided metadata associated with the entity. Keys must be unique.",
            ),
            "arrows": _array(arrow, "Arrow primitives"),
            "cubes": _array(cube, "Cube primitives"),
            "spheres": _array(sphere, "Sphere primitives"),
            "cylinders": _array(cylinder, "Cylinder primitives"),
            "lines": _array(line, "Line primitives"),
            "triangles": _array(triangles, "Triangle list primitives"),
            "texts": _array(text, "Text primitives"),
            "models": _array(model, "Model primitives"),
        },
    )
    return _object(
        SCENEUPDATE_SCHEMA_NAME,
        "An update to the entities displayed in a 3D scene",
        {
            "deletions": _array(deletion, "Scene entities to delete"),
            "entities": _array(entity, "Scene entities to add or replace"),
        },
        comment=True,
    )


POINTCLOUD_SCHEMA: dict[str, Any] = _build_pointcloud_schema()
SCENEUPDATE_SCHEMA: dict[str, Any] = _build_sceneupdate_schema()


# --------------------------------------------------------------------------------------------
# Message helpers


def time_to_foxglove(time: float) -> dict[str, int]:
    """Simulated time [s] -> Foxglove ``{"sec", "nsec"}``, rounded to the nearest nanosecond
    (the same rounding the MCAP writer uses for log times)."""
    t = float(time)
    if not np.isfinite(t) or t < 0:
        raise ValueError(f"time must be finite and >= 0, got {time!r}")
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _identity_pose() -> dict[str, Any]:
    return {
        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }


def _to_numpy_1d(name: str, values: Any) -> np.ndarray:
    if hasattr(values, "detach"):  # torch.Tensor, on any device
        values = values.detach().cpu().numpy()
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"point cloud field {name!r} must be 1-D (N,), got shape {arr.shape}")
    return arr


def pointcloud_message(
    time: float, fields: Mapping[str, Any], frame_id: str = "world"
) -> dict[str, Any]:
    """Build a JSON ``foxglove.PointCloud`` message.

    ``fields`` maps field names to 1-D arrays (numpy or torch, any float dtype) of equal length
    N; each is stored as little-endian FLOAT32, interleaved per point in the given order, so
    ``point_stride == 4 * len(fields)`` and field *i* sits at byte offset ``4 * i``.  The pose
    is the identity.  Foxglove needs at least two of ``x``, ``y``, ``z``.
    """
    if not fields:
        raise ValueError("a point cloud needs at least one field")
    columns = [(str(name), _to_numpy_1d(name, values)) for name, values in fields.items()]
    n = len(columns[0][1])
    for name, col in columns:
        if len(col) != n:
            raise ValueError(
                f"point cloud fields have different lengths: {columns[0][0]!r} has {n}, "
                f"{name!r} has {len(col)}"
            )
    packed = np.empty((n, len(columns)), dtype="<f4")
    for i, (_, col) in enumerate(columns):
        packed[:, i] = col
    return {
        "timestamp": time_to_foxglove(time),
        "frame_id": frame_id,
        "pose": _identity_pose(),
        "point_stride": 4 * len(columns),
        "fields": [{"name": name, "offset": 4 * i, "type": FLOAT32} for i, (name, _) in enumerate(columns)],
        "data": base64.b64encode(packed.tobytes()).decode("ascii"),
    }


def decode_pointcloud(msg: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Inverse of :func:`pointcloud_message` for any JSON ``foxglove.PointCloud``: returns
    ``{field name: (N,) array}`` in the field's own dtype (float32 for FLOAT32, float64 for
    FLOAT64, the integer types likewise).  Raises ``ValueError`` on an inconsistent layout."""
    stride = int(msg["point_stride"])
    data = msg["data"]
    raw = base64.b64decode(data) if isinstance(data, str) else bytes(data)
    fields = msg.get("fields") or []
    if not fields:
        return {}
    if stride <= 0:
        raise ValueError(f"point_stride must be positive, got {stride}")
    if len(raw) % stride:
        raise ValueError(f"point cloud data has {len(raw)} bytes, not a multiple of point_stride {stride}")
    n = len(raw) // stride
    out: dict[str, np.ndarray] = {}
    for field in fields:
        name, offset, ftype = field["name"], int(field["offset"]), int(field["type"])
        dtype = _NUMPY_DTYPES.get(ftype)
        if dtype is None:
            raise ValueError(f"point cloud field {name!r} has unsupported numeric type {ftype}")
        if offset < 0 or offset + dtype.itemsize > stride:
            raise ValueError(
                f"point cloud field {name!r} (offset {offset}, {dtype.itemsize} bytes) does not "
                f"fit in point_stride {stride}"
            )
        if n == 0:
            out[name] = np.empty(0, dtype=dtype.newbyteorder("="))
            continue
        view = np.ndarray(shape=(n,), dtype=dtype, buffer=raw, offset=offset, strides=(stride,))
        out[name] = view.astype(dtype.newbyteorder("="), copy=True)
    return out


def _scene_entity(time: float, entity_id: str, frame_id: str, **primitives: list) -> dict[str, Any]:
    """A ``foxglove.SceneEntity`` with every field the schema marks required: it replaces any
    earlier entity with the same id and never expires (zero lifetime); ``primitives`` fills the
    named primitive lists (``spheres=[...]``, ``triangles=[...]``), the others stay empty."""
    kinds = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
    unknown = set(primitives) - set(kinds)
    if unknown:
        raise ValueError(f"unknown primitive list(s) {sorted(unknown)}")
    return {
        "timestamp": time_to_foxglove(time),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        **{kind: list(primitives.get(kind, [])) for kind in kinds},
    }


def _rgba(color: Sequence[float]) -> dict[str, float]:
    r, g, b, a = (float(v) for v in color)
    return {"r": r, "g": g, "b": b, "a": a}


def sphere_primitives(
    centers: Any,
    diameter: float | Any,
    color: Sequence[float] = (1.0, 0.3, 0.1, 1.0),
) -> list[dict[str, Any]]:
    """``foxglove.SpherePrimitive`` s at ``centers`` ((N, 3) array-like, numpy or torch) with
    ``diameter`` (scalar or (N,)) and RGBA ``color``: the list of :func:`scene_update_spheres`,
    for a caller that keeps it while its spheres stay put (building it is half a frame's
    cost: 0.48 ms for 630 spheres, their JSON encoding 0.43 ms, 2-core VM)."""
    if hasattr(centers, "detach"):
        centers = centers.detach().cpu().numpy()
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if hasattr(diameter, "detach"):
        diameter = diameter.detach().cpu().numpy()
    d = np.broadcast_to(np.asarray(diameter, dtype=np.float64), (len(c),))
    rgba = _rgba(color)
    return [     # Python floats from tolist(): indexing numpy arrays per value is 4x slower
        {
            "pose": {
                "position": {"x": px, "y": py, "z": pz},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
            "size": {"x": di, "y": di, "z": di},
            "color": dict(rgba),
        }
        for (px, py, pz), di in zip(c.tolist(), d.tolist())
    ]


def scene_update_of_spheres(time: float, entity_id: str, spheres: list[dict[str, Any]],
                            frame_id: str = "world") -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` with one entity ``entity_id`` made of ``spheres`` (from
    :func:`sphere_primitives`; the list is read, not changed). The entity replaces any earlier
    one with the same id and never expires (zero lifetime)."""
    return {"deletions": [], "entities": [_scene_entity(time, entity_id, frame_id,
                                                        spheres=spheres)]}


def scene_update_spheres(
    time: float,
    entity_id: str,
    centers: Any,
    diameter: float | Any,
    color: Sequence[float] = (1.0, 0.3, 0.1, 1.0),
    frame_id: str = "world",
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` with one entity ``entity_id`` made of spheres at ``centers``
    ((N, 3) array-like, numpy or torch) with ``diameter`` (scalar or (N,)) and RGBA ``color``.
    The entity replaces any earlier one with the same id and never expires (zero lifetime).
    Every field the schema marks required is filled."""
    return scene_update_of_spheres(time, entity_id, sphere_primitives(centers, diameter, color),
                                   frame_id)


def scene_update_triangles(
    time: float,
    entity_id: str,
    vertices: Any,
    triangles: Any,
    color: Sequence[float] = (0.25, 0.55, 0.95, 1.0),
    frame_id: str = "world",
    decimals: int | None = None,
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` with one entity ``entity_id`` holding one
    ``foxglove.TriangleListPrimitive``: ``points`` are the mesh's ``vertices`` ((V, 3)) and
    ``indices`` its ``triangles`` ((T, 3) vertex indices, flattened: each vertex is written once,
    however many triangles share it), in one RGBA ``color``.  ``decimals`` rounds the
    coordinates (to keep the JSON short); None writes them in full."""
    if hasattr(vertices, "detach"):
        vertices = vertices.detach().cpu().numpy()
    if hasattr(triangles, "detach"):
        triangles = triangles.detach().cpu().numpy()
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles).reshape(-1, 3)
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise ValueError(f"triangle indices must lie in [0, {len(v)}), got "
                         f"[{t.min()}, {t.max()}]")
    if decimals is not None:
        v = np.round(v, decimals) + 0.0   # + 0.0: no negative zeros in the JSON
    points = [{"x": x, "y": y, "z": z} for x, y, z in v.tolist()]
    primitive = {
        "pose": _identity_pose(),
        "points": points,
        "color": _rgba(color),
        "colors": [],
        "indices": t.astype(np.int64).ravel().tolist(),
    }
    return {"deletions": [], "entities": [_scene_entity(time, entity_id, frame_id,
                                                        triangles=[primitive])]}


_JSON_TYPES = ("number", "integer", "string", "boolean")


def scalar_series_schema(title: str, fields: Mapping[str, str]) -> dict[str, Any]:
    """A flat JSON Schema for metric messages, e.g.
    ``scalar_series_schema("sphgraph.FrontPosition", {"time": "number", "x_front": "number"})``
    for messages like ``{"time": 0.5, "x_front": 1.2}``.  ``fields`` maps each property name to
    its JSON type (``number``, ``integer``, ``string`` or ``boolean``); all are required."""
    if not fields:
        raise ValueError("a scalar series schema needs at least one field")
    properties: dict[str, Any] = {}
    for name, jtype in fields.items():
        if jtype not in _JSON_TYPES:
            raise ValueError(f"field {name!r}: JSON type must be one of {_JSON_TYPES}, got {jtype!r}")
        properties[str(name)] = {"type": jtype}
    return {
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }

