"""Command lines of the example scripts: one ``--flag`` per config dataclass field, each explained in
``--help`` (the field's description and default), and user mistakes reported as one line.

* :func:`config_from_args` / :func:`config_parser`: argparse from a config dataclass; each flag's help is
  the field's ``field(metadata={"help": ...})`` or its entry in the class docstring's Google-style
  ``Args:`` block (:func:`field_descriptions`), followed by ``(default: ...)``.
* :class:`ArgumentParser`: argparse whose errors are one line, ``<prog>: error: <message>`` (exit status 2).
* :func:`user_errors`: turns the package's user-input errors raised while a script runs (a vault that is
  absent, has no such dataset, or has truncated files: :class:`~torchrl_coda.data.vault_format.VaultError`)
  into that one line. Every other exception (a bug) keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import inspect
import os
import re
import sys
from collections.abc import Callable, Iterator
from typing import NoReturn, TypeVar

from torchrl_coda.data.vault_format import VaultError, VaultNotFoundError, vault_uid_dir

__all__ = [
    "USER_ERRORS",
    "ArgumentParser",
    "check_vault",
    "config_from_args",
    "config_parser",
    "docstring_args",
    "fail",
    "field_descriptions",
    "name_the_flag",
    "show_default",
    "user_errors",
]

T = TypeVar("T")
_SCALARS = {"int": int, "float": float, "str": str}
_METAVARS = {"int": "N", "float": "X"}  # (str flags keep their name: --vault VAULT)
#: the exceptions :func:`user_errors` reports as one line: faults of the input, never of the program
USER_ERRORS: tuple[type[BaseException], ...] = (VaultError,)


# ------------------------------------------------------------------ one-line errors


def fail(message: str, prog: str | None = None) -> NoReturn:
    """Prints ``<prog>: error: <message>`` on one line to stderr and exits with status 2 (argparse's)."""
    prog = prog or os.path.basename(sys.argv[0]) or "python"
    sys.stderr.write(f"{prog}: error: {' '.join(str(message).split())}\n")
    raise SystemExit(2)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line (no usage block): ``<prog>: error: <message>``,
    exit status 2. ``--help`` still prints the usage and every flag."""

    def error(self, message: str) -> NoReturn:
        fail(message, self.prog)


@contextlib.contextmanager
def user_errors(prog: str | None = None, extra: tuple[type[BaseException], ...] = ()) -> Iterator[None]:
    """Reports the user-input errors raised inside the block as one line and exit status 2.

    Caught: :data:`USER_ERRORS` (a vault that is absent, has no such dataset, is of another version, is
    inconsistent or has truncated / damaged files) and the types in ``extra``. Anything else propagates
    with its traceback: a ``KeyError``, ``AttributeError`` or ``RuntimeError`` from deep inside is a bug.

    Examples:
        >>> if __name__ == "__main__":
        ...     with user_errors():
        ...         main()
    """
    try:
        yield
    except (*USER_ERRORS, *extra) as err:
        fail(str(err), prog)


def check_vault(vault: str | os.PathLike, uid: str, *, vault_flag: str = "--vault",
                uid_flag: str = "--dataset") -> None:
    """Checks, before any work, that ``vault`` holds the dataset ``uid``.

    Raises:
        ValueError: naming the flag, e.g. ``--dataset: no dataset 'Expert' in 2halfcheetah.vlt; available:
            Good, Medium, Poor, Replay`` or ``--vault: vault '/x.vlt' not found (...)``.
    """
    try:
        vault_uid_dir(vault, uid)
    except VaultNotFoundError as err:
        raise ValueError(f"{uid_flag if err.uid is not None else vault_flag}: {err}") from None


# ------------------------------------------------------------------ descriptions from docstrings

_SECTIONS = ("Args", "Arguments", "Attributes", "Parameters", "Fields")
_HEADER = re.compile(r"^\s*(\w+)\s*:\s*$")
_ENTRY = re.compile(r"^\s*(\*{0,2}[A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)*)\s*(?:\([^()]*\))?\s*:(?:\s+(.*))?$")
_ROLE = re.compile(r":[\w:]+:`(~?)([^`]*)`")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def _plain(text: str) -> str:
    """Docstring markup as plain text: ``:role:`~a.b.Name``` -> ``Name``, ````x```` -> ``x``, one line."""
    text = _ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), text)
    text = text.replace("``", "")
    return " ".join(text.split())


def docstring_args(doc: str | None) -> dict[str, str]:
    """``{name: text}`` of the ``Args:`` (or ``Attributes:`` / ``Parameters:``) blocks of a Google-style
    docstring.

    An entry is ``name: text``, ``name (type): text`` or ``a, b: text`` (both get the text), at the block's
    first indentation; the lines indented further (continuations, nested lists, paragraphs after a blank
    line) belong to it and are joined with spaces. A line indented no further than the header ends the block.
    """
    if not doc:
        return {}
    lines = inspect.cleandoc(doc).splitlines()
    out: dict[str, str] = {}
    i = 0
    while i < len(lines):
        header = _HEADER.match(lines[i])
        if not header or header.group(1) not in _SECTIONS:
            i += 1
            continue
        top, i = _indent(lines[i]), i + 1
        entry_indent, names, parts = None, [], []

        def close():
            if names:
                text = _plain(" ".join(parts))
                for name in names:
                    out[name] = text

        while i < len(lines):
            line = lines[i]
            if not line.strip():
                i += 1
                continue
            ind = _indent(line)
            if ind <= top:
                break
            if entry_indent is None:
                entry_indent = ind
            m = _ENTRY.match(line) if ind <= entry_indent else None
            if m:
                close()
                names = [n.strip().lstrip("*") for n in m.group(1).split(",")]
                parts = [m.group(2) or ""]
            elif names:
                parts.append(line.strip())
            i += 1
        close()
    return out


def field_descriptions(cls: type) -> dict[str, str]:
    """``{field name: description}`` of a dataclass's fields, for ``--help``.

    A field's description is its ``field(metadata={"help": ...})`` if given, else its entry in the ``Args:``
    (or ``Attributes:``) block of the class docstring, or, for an inherited field, of the nearest base class
    that documents it (:func:`docstring_args`; markup such as ````x```` is made plain). Fields described
    nowhere are left out (a documentation bug: ``tests/test_cli.py`` fails on them).
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # the most derived class's entry wins
        docs.update(docstring_args(klass.__dict__.get("__doc__")))
    out = {}
    for f in dataclasses.fields(cls):
        text = f.metadata.get("help") or docs.get(f.name)
        if text:
            out[f.name] = " ".join(str(text).split())
    return out


def show_default(value) -> str:
    """A default as one would type it: ``none``, ``off`` / ``on``, tuples space-separated, ``''``."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (tuple, list)):
        return " ".join(show_default(v) for v in value) if value else "empty"
    if isinstance(value, str):
        return value if value else "''"
    return str(value)


# ------------------------------------------------------------------ parsers from config dataclasses


def _type_name(f: dataclasses.Field) -> str:
    typ = f.type if isinstance(f.type, str) else (f.type.__name__ if isinstance(f.type, type) else str(f.type))
    return typ.replace(" ", "")


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def config_parser(cls: type, *, description: str | None = None) -> ArgumentParser:
    """The :class:`ArgumentParser` of :func:`config_from_args`: one ``--field-name`` per field of ``cls``.

    ``bool`` fields are switches (``--x``; ``--x/--no-x`` when the default is on), ``tuple[X, ...]``
    fields take one or more values of type X, ``int``/``float``/``str`` fields one value, and ``X | None``
    fields one value or ``none``. Each flag's help is the field's description (:func:`field_descriptions`)
    and its default.
    """
    p = ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    descriptions = field_descriptions(cls)
    for f in dataclasses.fields(cls):
        name, typ, default = "--" + f.name.replace("_", "-"), _type_name(f), _default(f)
        text = descriptions.get(f.name, "")
        required = default is dataclasses.MISSING
        kw = dict(default=None if required else default, required=required, dest=f.name)
        if typ == "bool":
            kw["action"] = argparse.BooleanOptionalAction if default is True else "store_true"
        elif typ.startswith("tuple["):
            item = typ[len("tuple["):].split(",")[0].rstrip("]")
            kw.update(nargs="+", type=_SCALARS.get(item, str))
        elif typ in _SCALARS:
            kw["type"] = _SCALARS[typ]
        elif typ.endswith("|None") and typ[: -len("|None")] in _SCALARS:
            kw["type"] = _optional(_SCALARS[typ[: -len("|None")]])
            text = f"{text} (a value, or 'none')".strip()
        else:
            raise TypeError(f"config_from_args: field {f.name!r} of {cls.__name__} has unsupported type {typ!r}")
        if kw.get("type") is not None and getattr(kw["type"], "__name__", "") in _METAVARS:
            kw["metavar"] = _METAVARS[kw["type"].__name__]
        suffix = "(required)" if required else f"(default: {show_default(default)})"
        action = p.add_argument(name, **kw)
        action.help = f"{text} {suffix}".strip().replace("%", "%%")  # (after: BooleanOptionalAction adds its own)
    return p


def config_from_args(
    cls: type[T],
    argv: list[str] | None = None,
    *,
    description: str | None = None,
    check: Callable[[dict], None] | None = None,
) -> T:
    """Parse ``argv`` into an instance of the dataclass ``cls`` (flags: :func:`config_parser`).

    An unknown flag, or a ``ValueError`` from ``cls(**kwargs)`` or then from ``check(kwargs)``, is reported by
    argparse as one line (``<prog>: error: --ratio must be in [0, 1], got 2.0``, exit status 2): a message
    that starts with a field's name (or ``Cls.field``) has it replaced by the flag.

    Args:
        cls: the config dataclass (field types written as strings, ``from __future__ import
            annotations`` style, or as types).
        argv: the arguments (default ``sys.argv[1:]``).
        description: the ``--help`` text (e.g. the script's ``__doc__``).
        check: optional extra validation of the parsed keyword arguments (e.g. :func:`check_vault`), run
            after the config is built (and has checked its fields), before the script does any work.
    """
    p = config_parser(cls, description=description)
    kw = vars(p.parse_args(argv))
    for f in dataclasses.fields(cls):
        if _type_name(f).startswith("tuple[") and kw.get(f.name) is not None:
            kw[f.name] = tuple(kw[f.name])
    try:
        cfg = cls(**kw)  # the fields' own checks first: they need no files
        if check is not None:
            check(kw)
    except ValueError as err:
        p.error(name_the_flag(cls, str(err)))
    return cfg


def name_the_flag(cls: type, message: str) -> str:
    """A config's ``ValueError`` message as a command line's: a leading field name (or ``Cls.field``) becomes
    its flag, ``"ratio must be in [0, 1], got 2.0"`` -> ``"--ratio must be in [0, 1], got 2.0"``."""
    m = re.match(rf"(?:{re.escape(cls.__name__)}\.)?([A-Za-z_]\w*)(?=\W|$)", message)
    if m and m.group(1) in {f.name for f in dataclasses.fields(cls)}:
        return "--" + m.group(1).replace("_", "-") + message[m.end():]
    return message


def _optional(convert: Callable[[str], object]) -> Callable[[str], object]:
    """An argparse type for ``X | None`` fields: ``none`` (any case) is ``None``."""

    def parse(text: str):
        return None if text.lower() == "none" else convert(text)

    parse.__name__ = getattr(convert, "__name__", "value")
    return parse
