"""The base of every configuration model: pydantic's lax mode takes ``true`` for ``1`` (a
number field given a boolean) and ``0.0`` for ``false`` (a boolean field given a number); a
job's configuration refuses both, naming the field."""

from __future__ import annotations

import types
import typing

from pydantic import BaseModel, model_validator


def _numeric(ann) -> bool:
    if typing.get_origin(ann) is typing.Annotated:
        ann = typing.get_args(ann)[0]
    if ann in (int, float):
        return True
    origin = typing.get_origin(ann)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(ann) if a is not type(None)]
        return bool(args) and all(_numeric(a) for a in args)
    return False


def _boolean(ann) -> bool:
    """``bool`` or ``bool | None``."""
    if ann is bool:
        return True
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(ann) if a is not type(None)]
        return args == [bool]
    return False


def _numbers(ann) -> bool:
    """A tuple or list of numbers."""
    if typing.get_origin(ann) in (tuple, list):
        args = [a for a in typing.get_args(ann) if a is not Ellipsis]
        return bool(args) and all(_numeric(a) for a in args)
    return False


class Config(BaseModel):
    @model_validator(mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, data):
        if isinstance(data, dict):
            for name, f in cls.model_fields.items():
                v = data.get(name)
                bad = isinstance(v, bool) and _numeric(f.annotation)
                bad |= (
                    isinstance(v, list | tuple)
                    and _numbers(f.annotation)
                    and any(isinstance(x, bool) for x in v)
                )
                if bad:
                    raise ValueError(f"{name}: numbers are expected, not booleans")
                if v is not None and not isinstance(v, bool) and _boolean(f.annotation):
                    raise ValueError(f"{name}: true or false is expected, not {v!r}")
        return data
