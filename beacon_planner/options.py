# Copyright 2026 The beacon_localization authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Planner options, declared once.

A method's options are the fields of a frozen dataclass made with :func:`option`: each field carries its type (the
annotation), default, help, metavar, range and choices. From that one declaration come

* the method's ``beacon plan`` flags (:func:`add_arguments`: ``--max-router-sets`` for ``max_router_sets``),
* the keys the planner node's ``options`` parameter accepts (:func:`option_names`), and
* the validation of given values, parsed flags or YAML alike (:func:`options_from`), with one-line errors naming
  the flag (the node names its parameter instead: :func:`beacon_planner.plan_run.node_error_text`).

Fields without :func:`option` metadata are settings the method fills in itself (a seed, a derived bound).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from beacon_sim.errors import ConfigError


@dataclass(frozen=True)
class Option:
    """How a dataclass field is offered to users (see :func:`option`)."""

    help: str
    metavar: str | tuple[str, ...] | None = None
    minimum: float | None = None
    maximum: float | None = None
    exclusive: bool = False  # the range excludes its ends
    choices: tuple[str, ...] | None = None
    nargs: str | None = None  # "+": a list of values (``repeat`` also: several lists)
    repeat: bool = False
    show_default: bool = True  # append "(default X)" to the help


def option(default: Any, help: str, **spec) -> Any:
    """
    Declare a user option as a dataclass field.

    For example: ``rho: float = option(0.5, "GP correlation", minimum=0)``.
    """
    return dataclasses.field(default=default, metadata={"option": Option(help, **spec)})


def flag(name: str) -> str:
    """Return the ``beacon plan`` flag of option ``name``."""
    return f"--{name.replace('_', '-')}"


def _kind(annotation: Any) -> type | None:
    """Return the value type of an annotation: ``int``, ``float``, ``bool``, ``str``; None for anything else (raw)."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)] or [annotation]
    kinds = [a for a in args if a in (bool, int, float, str)]
    return kinds[0] if len(kinds) == 1 else None


def option_fields(cls: type) -> list[tuple[dataclasses.Field, Option, type | None]]:
    """(field, option, value type) of each user option of ``cls``, in declaration order."""
    hints = typing.get_type_hints(cls)
    return [(f, f.metadata["option"], _kind(hints[f.name])) for f in dataclasses.fields(cls) if "option" in f.metadata]


def option_names(cls: type | None) -> list[str]:
    return [] if cls is None else [f.name for f, _, _ in option_fields(cls)]


def _help(field: dataclasses.Field, opt: Option) -> str:
    text = opt.help
    if opt.show_default and field.default is not None and field.default is not dataclasses.MISSING \
            and field.default != () and not isinstance(field.default, bool):
        text += f" (default {field.default:g})" if isinstance(field.default, float) else f" (default {field.default})"
    return text


def add_arguments(cls: type, parser, *, skip: set[str] = frozenset()) -> None:
    """
    Add one flag per option of ``cls`` to ``parser`` (an argparse parser or group), except those in ``skip``.

    Defaults are left to :func:`options_from`, so a flag not given is absent (``default=SUPPRESS``).
    """
    for field, opt, kind in option_fields(cls):
        if field.name in skip:
            continue
        kwargs: dict[str, Any] = {"help": _help(field, opt), "default": argparse.SUPPRESS, "dest": field.name}
        if kind is bool:
            kwargs["action"] = "store_true"
        else:
            if kind is not None:
                kwargs["type"] = kind
            if opt.metavar is not None:
                kwargs["metavar"] = opt.metavar
            if opt.choices is not None:
                kwargs["choices"] = list(opt.choices)
            if opt.nargs is not None:
                kwargs["nargs"] = opt.nargs
            if opt.repeat:
                kwargs["action"] = "append"
        parser.add_argument(flag(field.name), **kwargs)


def check_value(name: str, value: Any, opt: Option, kind: type | None) -> Any:
    """One given value checked against its declaration (ConfigError naming the flag); returns it converted."""
    where = flag(name)
    if kind is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError(where, None, f"expected true or false, got {value!r}")
        return bool(value)
    if kind is int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise ConfigError(where, None, f"expected an integer, got {value!r}")
        value = int(value)
    elif kind is float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not math.isfinite(float(value)):
            raise ConfigError(where, None, f"expected a finite number, got {value!r}")
        value = float(value)
    elif kind is str:
        if not isinstance(value, str):
            raise ConfigError(where, None, f"expected a string, got {value!r}")
    if opt.choices is not None and value not in opt.choices:
        raise ConfigError(where, None, f"expected one of {', '.join(opt.choices)}, got {value!r}")
    if kind in (int, float):
        low, high = opt.minimum, opt.maximum
        below = low is not None and (value <= low if opt.exclusive else value < low)
        above = high is not None and (value >= high if opt.exclusive else value > high)
        if below or above:
            left, right = ("(", ")") if opt.exclusive else ("[", "]")
            if high is None:
                span = f"> {low:g}" if opt.exclusive else f">= {low:g}"
            elif low is None:
                span = f"< {high:g}" if opt.exclusive else f"<= {high:g}"
            else:
                span = f"in {left}{low:g}, {high:g}{right}"
            raise ConfigError(where, None, f"must be {span}, got {value:g}")
    return value


def options_from(cls: type, given: Mapping[str, Any] | None = None, **settings) -> Any:
    """
    Build an instance of ``cls`` from ``given``, every value checked against its declaration.

    ``given`` maps option name -> value (None or absent: the default); ``settings`` fill fields that are not options
    (a seed). Unknown names raise ConfigError.
    """
    declared = {f.name: (opt, kind) for f, opt, kind in option_fields(cls)}
    values = {}
    for name, value in (given or {}).items():
        if name not in declared:
            raise ConfigError(flag(name), None, f"not an option here (options: "
                                                f"{', '.join(flag(n) for n in declared) or 'none'})")
        if value is not None:
            values[name] = check_value(name, value, *declared[name])
    return cls(**values, **settings)
