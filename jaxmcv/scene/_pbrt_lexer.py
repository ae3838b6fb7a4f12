"""pbrt-v4 scene text → tokens with line numbers, and typed parameter lists (for `_pbrt`).

`Lexer` yields quoted strings, brackets and bare words with their lines; `read_param` reads one
``"type name" value`` pair into a `Param`; `Params` holds a directive's parameters (and the
Attribute defaults) behind typed look-ups that record what was used, so the loader can warn about
the rest.
"""

from __future__ import annotations

import math
import re

import numpy as np

from jaxmcv.errors import SceneError
from jaxmcv.scene._raw import clip

_SKIP = re.compile(r"(?:\s+|#[^\n]*)+")
_TOKEN = re.compile(r'"((?:[^"\\\n]|\\.)*)"|(\[)|(\])|([^\s"\[\]#]+)')
_ESCAPES = {"b": "\b", "f": "\f", "n": "\n", "r": "\r", "t": "\t", "\\": "\\", "'": "'", '"': '"'}


class Tok:
    __slots__ = ("kind", "value", "line")

    def __init__(self, kind, value, line):
        self.kind, self.value, self.line = kind, value, line  # kind: "str" | "word" | "[" | "]"

    def show(self):
        """The token as written, for a message (`clip`ped: a token may be a whole file long)."""
        return f'"{clip(self.value)}"' if self.kind == "str" else clip(self.value)


class Lexer:
    """Tokens of one file, with line numbers: quoted strings, brackets, bare words and numbers."""

    def __init__(self, text: str, display: str):
        self.text, self.display, self.pos, self.line, self._peeked = text, display, 0, 1, None

    def where(self, line) -> str:
        return f"{self.display}:{line}"

    def next(self) -> Tok | None:
        if self._peeked is not None:
            tok, self._peeked = self._peeked, None
            return tok
        m = _SKIP.match(self.text, self.pos)
        if m:
            self.line += self.text.count("\n", m.start(), m.end())
            self.pos = m.end()
        if self.pos >= len(self.text):
            return None
        m = _TOKEN.match(self.text, self.pos)
        if m is None:
            raise SceneError(self.where(self.line), "unterminated quoted string")
        self.pos = m.end()
        if m.group(1) is not None:
            s = m.group(1)
            if "\\" in s:
                s = re.sub(r"\\(.)", lambda e: _ESCAPES.get(e.group(1), e.group(1)), s)
            return Tok("str", s, self.line)
        if m.group(2):
            return Tok("[", "[", self.line)
        if m.group(3):
            return Tok("]", "]", self.line)
        return Tok("word", m.group(4), self.line)

    def peek(self) -> Tok | None:
        if self._peeked is None:
            self._peeked = self.next()
        return self._peeked

    def fast_numbers(self) -> np.ndarray | None:
        """After a "[": the numbers up to the matching "]" in one go, or None (then tokenise)."""
        if self._peeked is not None:
            return None
        j = self.text.find("]", self.pos)
        chunk = self.text[self.pos:j] if j >= 0 else ""
        if j < 0 or '"' in chunk or "#" in chunk or "[" in chunk:
            return None
        try:
            values = np.array(chunk.split(), dtype=np.float64)
        except ValueError:
            return None
        self.line += chunk.count("\n")
        self.pos = j + 1
        return values


def number(tok: Tok) -> float | None:
    try:
        return float(tok.value) if tok.kind == "word" else None
    except ValueError:
        return None


_TYPE_ALIASES = {"point": "point3", "vector": "vector3", "normal3": "normal", "color": "rgb"}
_NUMERIC = {"integer", "float", "point2", "vector2", "point3", "vector3", "normal", "rgb",
            "blackbody"}
_TYPES = _NUMERIC | {"spectrum", "bool", "string", "texture"}


class Param:
    __slots__ = ("type", "name", "values", "where")

    def __init__(self, type_, name, values, where):
        self.type, self.name, self.values, self.where = type_, name, values, where

    @property
    def decl(self):
        return f'"{self.type} {clip(self.name)}"'


def read_param(lex: Lexer, decl: Tok) -> Param:
    where = lex.where(decl.line)
    parts = decl.value.split()
    shown = clip(decl.value)
    if len(parts) != 2:
        raise SceneError(where, f'malformed parameter declaration "{shown}"; expected '
                                '"type name", e.g. "float radius"')
    type_, name = _TYPE_ALIASES.get(parts[0], parts[0]), parts[1]
    if type_ not in _TYPES:
        raise SceneError(where, f'parameter "{shown}" has unknown type "{clip(parts[0])}"; expected '
                                f"one of {', '.join(sorted(_TYPES))}")
    tok = lex.next()
    if tok is None:
        raise SceneError(where, f'parameter "{shown}" has no value')
    if tok.kind == "[":
        fast = lex.fast_numbers()
        if fast is not None:
            items = fast
        else:
            items = []
            while True:
                t = lex.next()
                if t is None:
                    raise SceneError(where, f'parameter "{shown}": "[" is never closed')
                if t.kind == "]":
                    break
                if t.kind == "[":
                    raise SceneError(lex.where(t.line), f'parameter "{shown}": nested "["')
                items.append(t)
    elif tok.kind in ("str", "word"):
        items = [tok]  # a bare single value: "string filter" "trilinear"
    else:
        raise SceneError(lex.where(tok.line), f'parameter "{shown}": unexpected "]"')
    return Param(type_, name, _convert(type_, shown, items, where), where)


def _convert(type_, decl, items, where):
    if isinstance(items, np.ndarray):
        if type_ in ("string", "texture", "bool"):
            raise SceneError(where, f'parameter "{decl}" expects {_kind_of(type_)}; got numbers')
        return items
    if type_ == "bool":
        out = []
        for t in items:
            if t.value not in ("true", "false"):
                raise SceneError(where, f'parameter "{decl}" expects true or false; got {t.show()}')
            out.append(t.value == "true")
        return out
    if type_ in ("string", "texture") or (type_ == "spectrum" and items and items[0].kind == "str"):
        if any(t.kind != "str" for t in items):
            raise SceneError(where, f'parameter "{decl}" expects quoted strings')
        return [t.value for t in items]
    nums = [number(t) for t in items]
    if any(v is None for v in nums):
        bad = next(t for t, v in zip(items, nums) if v is None)
        raise SceneError(where, f'parameter "{decl}" expects numbers; got {bad.show()}')
    return np.array(nums, dtype=np.float64)


def _kind_of(type_):
    return {"bool": "true or false", "string": "quoted strings", "texture": "a texture name"}.get(
        type_, "numbers")


class Params:
    """The parameter list of one directive: typed look-ups that mark what was used."""

    def __init__(self, owner: str, params: list[Param], defaults: dict | None = None):
        self.owner, self.own, self.defaults, self.used = owner, {}, defaults or {}, set()
        for p in params:
            if p.name in self.own:
                raise SceneError(p.where, f'{owner}: parameter "{clip(p.name)}" is given twice')
            self.own[p.name] = p

    def _get(self, name) -> Param | None:  # given on the directive, else by an Attribute
        return self.own.get(name) or self.defaults.get(name)

    def find(self, name, types) -> Param | None:
        p = self._get(name)
        if p is None:
            return None
        self.used.add(name)
        if p.type not in types:
            want = " or ".join(f'"{t} {name}"' for t in types)
            raise SceneError(p.where, f"{self.owner}: parameter {p.decl} has the wrong type; "
                                      f"expected {want}")
        return p

    def has(self, name) -> bool:
        return name in self.own or name in self.defaults

    def at(self, name) -> str | None:
        """file:line of parameter ``name`` (given on the directive or by an Attribute)."""
        p = self._get(name)
        return p.where if p is not None else None

    def one(self, name, type_, default):
        p = self.find(name, (type_,))
        if p is None:
            return default
        if len(p.values) != 1:
            raise SceneError(p.where, f"{self.owner}: parameter {p.decl} takes 1 value; "
                                      f"got {len(p.values)}")
        v = p.values[0]
        if type_ in ("integer", "float") and not math.isfinite(v):
            raise SceneError(p.where, f"{self.owner}: parameter {p.decl} is {v}; expected a finite "
                                      f"{'integer' if type_ == 'integer' else 'number'}")
        if type_ == "integer":
            if v != int(v):
                raise SceneError(p.where, f"{self.owner}: parameter {p.decl} expects an integer; "
                                          f"got {v}")
            return int(v)
        return float(v) if type_ == "float" else v

    def array(self, name, type_, width, *, integer=False) -> np.ndarray | None:
        p = self.find(name, (type_,))
        if p is None:
            return None
        v = np.asarray(p.values, dtype=np.float64)
        if v.size == 0 or v.size % width:
            raise SceneError(p.where, f"{self.owner}: parameter {p.decl} needs a non-empty "
                                      f"multiple of {width} values; got {v.size}")
        if integer:
            if not np.all((v == np.round(v)) & (np.abs(v) < 2.0**53)):
                bad = v[~((v == np.round(v)) & (np.abs(v) < 2.0**53))][0]
                raise SceneError(p.where, f"{self.owner}: parameter {p.decl} expects integers "
                                          f"(of magnitude below 2^53); got {bad}")
            return v.astype(np.int64).reshape(-1, width) if width > 1 else v.astype(np.int64)
        return v.reshape(-1, width) if width > 1 else v

    def ignore(self, *names):
        self.used.update(n for n in names if n in self.own)

    def unused(self) -> list[Param]:
        return [p for n, p in self.own.items() if n not in self.used]
