"""Declarative parameter specs, shared by the ROS nodes and the ROS-free runner.

The idea of generate_parameter_library, without the tool: each node (and the
``ltdm run`` runner) declares one :class:`ParamSet` of :class:`Param`; the node
turns it into rclpy ParameterDescriptors (``ltdm_msgs_py.ros.declare_params``),
and the runner validates YAML/command-line values with the same
:meth:`ParamSet.validate`, so both reject the same values with the same reason (but for a
run-time change outside a declared range: rclpy's descriptor check refuses it first, in its
own words).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import ParameterError

_TYPES = {
    "bool": bool,
    "int": int,
    "double": float,
    "string": str,
    "double_array": list,
    "string_array": list,
}


@dataclass(frozen=True)
class Param:
    """One parameter.

    Attributes:
        name: dotted ROS parameter name.
        type: "bool", "int", "double", "string", "double_array" or "string_array".
        default: default value, stored validated as ``type`` (``1`` for a double is ``1.0``).
        description: what it is, with its unit.
        min, max: inclusive numeric range (for arrays: of every element).
        choices: allowed values of a string parameter.
        read_only: cannot change once the node runs (unsafe mid-trial).
        length: required length of an array parameter (None: any).
    """

    name: str
    type: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    length: int | None = None

    def __post_init__(self) -> None:
        if self.type not in _TYPES:
            raise ValueError(f"parameter {self.name}: unknown type {self.type!r}")
        # Kept as its type (1 for a double is 1.0): rclpy types a parameter by its default, and
        # an INTEGER "double" would then refuse every non-integer value.
        object.__setattr__(self, "default", self.validate(self.default))

    def coerce(self, value: Any) -> Any:
        """Return ``value`` as this parameter's type, or raise ParameterError."""
        t = self.type
        if t == "bool":
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "false"):
                return value.lower() == "true"
            raise ParameterError(f"{self.name}: expected a bool, got {value!r}")
        if t == "int":
            if isinstance(value, bool) or not isinstance(value, (int, str)):
                if isinstance(value, float) and value.is_integer():
                    return int(value)
                raise ParameterError(f"{self.name}: expected an integer, got {value!r}")
            try:
                return int(value)
            except ValueError:
                raise ParameterError(f"{self.name}: expected an integer, got {value!r}") from None
        if t == "double":
            if isinstance(value, bool):
                raise ParameterError(f"{self.name}: expected a number, got {value!r}")
            try:
                return float(value)
            except (TypeError, ValueError, OverflowError):
                raise ParameterError(f"{self.name}: expected a number, got {value!r}") from None
        if t == "string":
            if not isinstance(value, str):
                raise ParameterError(f"{self.name}: expected a string, got {value!r}")
            return value
        if isinstance(value, str) or not isinstance(value, Iterable):
            raise ParameterError(f"{self.name}: expected a list, got {value!r}")
        items = list(value)
        if t == "double_array":
            if any(isinstance(v, bool) for v in items):  # as a bool for a double: not a number
                raise ParameterError(f"{self.name}: expected a list of numbers, got {value!r}")
            try:
                return [float(v) for v in items]
            except (TypeError, ValueError, OverflowError):
                raise ParameterError(f"{self.name}: expected a list of numbers, got {value!r}") from None
        if not all(isinstance(v, str) for v in items):
            raise ParameterError(f"{self.name}: expected a list of strings, got {value!r}")
        return items

    def validate(self, value: Any) -> Any:
        """Coerce and check ``value``; return it or raise ParameterError with the reason."""
        v = self.coerce(value)
        numbers = v if self.type == "double_array" else [v] if self.type in ("int", "double") else []
        for x in numbers:
            if isinstance(x, float) and not math.isfinite(x):
                raise ParameterError(f"{self.name}: {x} is not finite")
            if self.min is not None and x < self.min:
                raise ParameterError(f"{self.name}: {x} is below the minimum {self.min}")
            if self.max is not None and x > self.max:
                raise ParameterError(f"{self.name}: {x} is above the maximum {self.max}")
        if self.choices is not None and v not in self.choices:
            raise ParameterError(f"{self.name}: {v!r} is not one of {', '.join(self.choices)}")
        if self.length is not None and len(v) != self.length:
            raise ParameterError(f"{self.name}: expected {self.length} values, got {len(v)}")
        return v


def did_you_mean(name: str, names: Iterable[str]) -> str:
    """`` (did you mean X?)`` for the nearest of ``names`` to the unknown ``name``, or ""."""
    near = difflib.get_close_matches(str(name), list(names), n=1)
    return f" (did you mean {near[0]}?)" if near else ""


@dataclass(frozen=True)
class ParamSet:
    """An ordered, named collection of parameters.

    ``removed``: names the set had once -> why they are gone and what to do instead; such a
    name is refused with that reason (:meth:`removed_message`), not as a typo of the nearest
    name (a removed ``effects.friction_v0`` was offered "did you mean effects.friction_mu_phi?").
    """

    params: tuple[Param, ...]
    removed: Mapping[str, str] = field(default_factory=dict, compare=False)
    by_name: dict[str, Param] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        if len(set(names)) != len(names):
            raise ValueError("duplicate parameter names")
        object.__setattr__(self, "by_name", {p.name: p for p in self.params})

    def __iter__(self):
        return iter(self.params)

    def removed_message(self, name: str, shown: str | None = None) -> str:
        """The refusal of the removed ``name`` (as ``shown``, e.g. with a prefix), or ""."""
        why = self.removed.get(name)
        return f"{shown or name} is no more: {why}" if why else ""

    def __getitem__(self, name: str) -> Param:
        try:
            return self.by_name[name]
        except KeyError:
            if name in self.removed:
                raise ParameterError(self.removed_message(name)) from None
            raise ParameterError(f"unknown parameter {name!r}{did_you_mean(name, self.by_name)}") from None

    def defaults(self) -> dict[str, Any]:
        """Every parameter's default, by name (lists as copies: changing one leaves the spec)."""
        return {p.name: list(p.default) if isinstance(p.default, list) else p.default for p in self.params}

    def validate(self, values: Mapping[str, Any], *, partial: bool = False) -> dict[str, Any]:
        """Check ``values`` (unknown names are errors).

        Returns the defaults updated with the validated values (only the
        validated values when ``partial``).
        """
        out = {} if partial else self.defaults()
        for name, value in values.items():
            out[name] = self[name].validate(value)
        return out

    def merged(self, *others: ParamSet) -> ParamSet:
        """This set followed by the parameters of ``others``."""
        params, removed = list(self.params), dict(self.removed)
        for o in others:
            params.extend(o.params)
            removed.update(o.removed)
        return ParamSet(tuple(params), removed)


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested YAML mappings into dotted names: {"a": {"b": 1}} -> {"a.b": 1}."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out
