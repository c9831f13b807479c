"""The JSON Schemas of Foxglove's `foxglove.SceneUpdate` and `foxglove.FrameTransforms`, generated here.

The message definitions below (field names, types, enums, in Foxglove's order) are turned into JSON Schemas
the way Foxglove's own generator does it: a message is an object with every field required, `float64` a
number, `uint32` a non-negative integer, `bytes` a base64 string, `time`/`duration` objects of `sec` and
`nsec`, an enum a `oneOf` of titled constants, an array field an array of its type. The result equals the
schemas of the `@foxglove/schemas` package (2.1) in every keyword but the human-readable descriptions,
which are shorter here; tests/test_scene_viewer.py checks that against the package itself.
"""

from __future__ import annotations

import json
from typing import Any, Final

# name -> (description, fields); a field is (name, type, is_array). Types: a message of this table, an enum
# of ENUMS, or one of the primitives of `_primitive`.
MESSAGES: Final[dict[str, tuple[str, list[tuple[str, str, bool]]]]] = {
    "Vector3": ("A vector in 3D space", [("x", "float64", False), ("y", "float64", False), ("z", "float64", False)]),
    "Point3": ("A point in 3D space", [("x", "float64", False), ("y", "float64", False), ("z", "float64", False)]),
    "Quaternion": ("A rotation as a unit quaternion",
                   [("x", "float64", False), ("y", "float64", False), ("z", "float64", False), ("w", "float64", False)]),
    "Pose": ("A position and orientation", [("position", "Vector3", False), ("orientation", "Quaternion", False)]),
    "Color": ("A colour, RGBA in [0, 1]",
              [("r", "float64", False), ("g", "float64", False), ("b", "float64", False), ("a", "float64", False)]),
    "KeyValuePair": ("A key and its value", [("key", "string", False), ("value", "string", False)]),
    "ArrowPrimitive": ("An arrow", [("pose", "Pose", False), ("shaft_length", "float64", False),
                                    ("shaft_diameter", "float64", False), ("head_length", "float64", False),
                                    ("head_diameter", "float64", False), ("color", "Color", False)]),
    "CubePrimitive": ("A box", [("pose", "Pose", False), ("size", "Vector3", False), ("color", "Color", False)]),
    "SpherePrimitive": ("A sphere or ellipsoid",
                        [("pose", "Pose", False), ("size", "Vector3", False), ("color", "Color", False)]),
    "CylinderPrimitive": ("A cylinder, cone or truncated cone",
                          [("pose", "Pose", False), ("size", "Vector3", False), ("bottom_scale", "float64", False),
                           ("top_scale", "float64", False), ("color", "Color", False)]),
    "LinePrimitive": ("A line strip, loop or list",
                      [("type", "LineType", False), ("pose", "Pose", False), ("thickness", "float64", False),
                       ("scale_invariant", "boolean", False), ("points", "Point3", True), ("color", "Color", False),
                       ("colors", "Color", True), ("indices", "uint32", True)]),
    "TriangleListPrimitive": ("A set of triangles",
                              [("pose", "Pose", False), ("points", "Point3", True), ("color", "Color", False),
                               ("colors", "Color", True), ("indices", "uint32", True)]),
    "TextPrimitive": ("A text label", [("pose", "Pose", False), ("billboard", "boolean", False),
                                       ("font_size", "float64", False), ("scale_invariant", "boolean", False),
                                       ("color", "Color", False), ("text", "string", False)]),
    "ModelPrimitive": ("A 3D model", [("pose", "Pose", False), ("scale", "Vector3", False), ("color", "Color", False),
                                      ("override_color", "boolean", False), ("url", "string", False),
                                      ("media_type", "string", False), ("data", "bytes", False)]),
    "SceneEntity": ("A visual element in a 3D scene, made of primitives in one frame",
                    [("timestamp", "time", False), ("frame_id", "string", False), ("id", "string", False),
                     ("lifetime", "duration", False), ("frame_locked", "boolean", False),
                     ("metadata", "KeyValuePair", True), ("arrows", "ArrowPrimitive", True),
                     ("cubes", "CubePrimitive", True), ("spheres", "SpherePrimitive", True),
                     ("cylinders", "CylinderPrimitive", True), ("lines", "LinePrimitive", True),
                     ("triangles", "TriangleListPrimitive", True), ("texts", "TextPrimitive", True),
                     ("models", "ModelPrimitive", True)]),
    "SceneEntityDeletion": ("A command to remove entities from a 3D scene",
                            [("timestamp", "time", False), ("type", "SceneEntityDeletionType", False),
                             ("id", "string", False)]),
    "SceneUpdate": ("An update to the entities displayed in a 3D scene",
                    [("deletions", "SceneEntityDeletion", True), ("entities", "SceneEntity", True)]),
    "FrameTransform": ("The pose of a child frame in its parent frame",
                       [("timestamp", "time", False), ("parent_frame_id", "string", False),
                        ("child_frame_id", "string", False), ("translation", "Vector3", False),
                        ("rotation", "Quaternion", False)]),
    "FrameTransforms": ("An array of FrameTransform messages", [("transforms", "FrameTransform", True)]),
}

ENUMS: Final[dict[str, tuple[str, list[tuple[str, int]]]]] = {
    "LineType": ("How a line's points are joined", [("LINE_STRIP", 0), ("LINE_LOOP", 1), ("LINE_LIST", 2)]),
    "SceneEntityDeletionType": ("Which entities a deletion removes", [("MATCHING_ID", 0), ("ALL", 1)]),
}

COMMENT = "Generated by coop (ego/scene/schemas.py) from Foxglove's message definitions"


def _primitive(kind: str) -> dict[str, Any]:
    if kind == "float64":
        return {"type": "number"}
    if kind == "uint32":
        return {"type": "integer", "minimum": 0}
    if kind == "string":
        return {"type": "string"}
    if kind == "boolean":
        return {"type": "boolean"}
    if kind == "bytes":
        return {"type": "string", "contentEncoding": "base64"}
    if kind in ("time", "duration"):
        sec: dict[str, Any] = {"type": "integer", "minimum": 0} if kind == "time" else {"type": "integer"}
        return {"type": "object", "title": kind,
                "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
    raise KeyError(f"unknown field type {kind!r}")


def _field(kind: str) -> dict[str, Any]:
    if kind in MESSAGES:
        return message_schema(kind, top=False)
    if kind in ENUMS:
        desc, values = ENUMS[kind]
        return {"title": f"foxglove.{kind}", "description": desc,
                "oneOf": [{"title": name, "const": value} for name, value in values]}
    return _primitive(kind)


def message_schema(name: str, top: bool = True) -> dict[str, Any]:
    """The JSON Schema of Foxglove message `name` (e.g. "SceneUpdate"), as a dict."""
    desc, fields = MESSAGES[name]
    props: dict[str, Any] = {}
    for fname, kind, is_array in fields:
        sub = _field(kind)
        props[fname] = {"type": "array", "items": sub} if is_array else sub
    out: dict[str, Any] = {"title": f"foxglove.{name}", "description": desc}
    if top:
        out["$comment"] = COMMENT
    out.update({"type": "object", "properties": props, "required": [f for f, _, _ in fields]})
    return out


def schema_bytes(name: str) -> bytes:
    """The schema of `name` as the bytes an MCAP channel stores (compact JSON, keys in definition order)."""
    return json.dumps(message_schema(name), separators=(",", ":")).encode()


SCENE_UPDATE: Final = "foxglove.SceneUpdate"
FRAME_TRANSFORMS: Final = "foxglove.FrameTransforms"
