"""A strict validator for the subset of JSON Schema our message schemas use.

The schemas themselves are plain JSON Schema (draft 2020-12) and are what MCAP channels carry, so standard
tools can read the recordings; this module checks payloads against them without a dependency. Supported
keywords: type, properties, required, additionalProperties (false), items, minItems, maxItems, minimum,
maximum, enum, const, maxLength, pattern, maxProperties, additionalProperties (false or a schema). Anything else in a schema is a programming error.
"""

from __future__ import annotations

import math
import re
from typing import Any

from shared.errors import MessageError

_TYPES: dict[str, tuple[type, ...]] = {
    "object": (dict,),
    "array": (list,),
    "string": (str,),
    "boolean": (bool,),
    "null": (type(None),),
}


def _is_type(value: Any, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _TYPES[name])


def validate(value: Any, schema: dict[str, Any], path: str = "$") -> None:
    """Raise MessageError('invalid' | 'out_of_range' | 'non_finite', ...) if `value` breaks `schema`."""
    types = schema.get("type")
    if types is not None:
        names = types if isinstance(types, list) else [types]
        if not any(_is_type(value, n) for n in names):
            raise MessageError("invalid", f"{path}: expected {'/'.join(names)}, got {type(value).__name__}")
    if "const" in schema and value != schema["const"]:
        raise MessageError("invalid", f"{path}: expected {schema['const']!r}, got {value!r}")
    if "enum" in schema and value not in schema["enum"]:
        raise MessageError("invalid", f"{path}: expected one of {schema['enum']}, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise MessageError("non_finite", f"{path}: {value}")
    if _is_type(value, "number"):
        if "minimum" in schema and value < schema["minimum"]:
            raise MessageError("out_of_range", f"{path}: {value} < minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            raise MessageError("out_of_range", f"{path}: {value} > maximum {schema['maximum']}")
    if isinstance(value, str):
        if "maxLength" in schema and len(value) > schema["maxLength"]:
            raise MessageError("invalid", f"{path}: string longer than {schema['maxLength']}")
        if "pattern" in schema and not re.fullmatch(schema["pattern"], value):
            raise MessageError("invalid", f"{path}: {value[:40]!r} does not match {schema['pattern']}")
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            raise MessageError("invalid", f"{path}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            raise MessageError("too_large", f"{path}: more than {schema['maxItems']} items")
        item_schema = schema.get("items")
        if item_schema is not None:
            for i, item in enumerate(value):
                validate(item, item_schema, f"{path}[{i}]")
    if isinstance(value, dict):
        for name in schema.get("required", []):
            if name not in value:
                raise MessageError("invalid", f"{path}: missing field '{name}'")
        props = schema.get("properties", {})
        extra_schema = schema.get("additionalProperties", True)
        if "maxProperties" in schema and len(value) > schema["maxProperties"]:
            raise MessageError("too_large", f"{path}: more than {schema['maxProperties']} fields")
        for key in value:
            if key in props:
                continue
            if extra_schema is False:
                raise MessageError("invalid", f"{path}: unexpected field {key[:40]!r}")
            if isinstance(extra_schema, dict):
                if len(key) > 64:
                    raise MessageError("invalid", f"{path}: field name longer than 64")
                validate(value[key], extra_schema, f"{path}.{key[:40]}")
        for name, sub in props.items():
            if name in value:
                validate(value[name], sub, f"{path}.{name}")
