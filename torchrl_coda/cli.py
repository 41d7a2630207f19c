"""Command lines from config dataclasses: one ``--flag`` per field, for the example scripts."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Callable, TypeVar

T = TypeVar("T")
_SCALARS = {"int": int, "float": float, "str": str}


def config_from_args(
    cls: type[T],
    argv: list[str] | None = None,
    *,
    description: str | None = None,
    check: Callable[[dict], None] | None = None,
) -> T:
    """Parse ``argv`` into an instance of the dataclass ``cls``.

    Each field becomes ``--field-name``: ``bool`` fields are switches, ``tuple[X, ...]`` fields
    take one or more values of type X, ``int``/``float``/``str`` fields one value, and
    ``X | None`` fields one value or ``none``. An unknown
    flag, or a ``ValueError`` from ``check(kwargs)`` or from ``cls(**kwargs)``, is reported by
    argparse (usage message, exit status 2).

    Args:
        cls: the config dataclass (field types written as strings, ``from __future__ import
            annotations`` style).
        argv: the arguments (default ``sys.argv[1:]``).
        description: the ``--help`` text (e.g. the script's ``__doc__``).
        check: optional extra validation of the parsed keyword arguments.
    """
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    tuples = []
    for f in dataclasses.fields(cls):
        name, typ = "--" + f.name.replace("_", "-"), str(f.type).replace(" ", "")
        if typ == "bool":
            p.add_argument(name, action="store_true", default=f.default)
        elif typ.startswith("tuple["):
            item = typ[len("tuple["):].split(",")[0].rstrip("]")
            p.add_argument(name, nargs="+", type=_SCALARS.get(item, str), default=f.default)
            tuples.append(f.name)
        elif typ in _SCALARS:
            p.add_argument(name, type=_SCALARS[typ], default=f.default)
        elif typ.endswith("|None") and typ[: -len("|None")] in _SCALARS:
            p.add_argument(name, type=_optional(_SCALARS[typ[: -len("|None")]]), default=f.default,
                           help="a value, or 'none'")
        else:
            raise TypeError(f"config_from_args: field {f.name!r} has unsupported type {typ!r}")
    kw = vars(p.parse_args(argv))
    for name in tuples:
        kw[name] = tuple(kw[name])
    try:
        if check is not None:
            check(kw)
        return cls(**kw)
    except ValueError as err:
        p.error(str(err))


def _optional(convert: Callable[[str], object]) -> Callable[[str], object]:
    """An argparse type for ``X | None`` fields: ``none`` (any case) is ``None``."""

    def parse(text: str):
        return None if text.lower() == "none" else convert(text)

    parse.__name__ = getattr(convert, "__name__", "value")
    return parse
