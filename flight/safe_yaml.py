"""Safe loading of small YAML files written by people (mission files, configs): hostile input is refused,
cheaply, before any expensive work, with one `SafeYamlError` whose message is one bounded line.

What is refused (docs/missions.md, "Limits"):
- a file that is not a regular file (a FIFO, a device, a folder), larger than `MAX_FILE_BYTES`, or not
  UTF-8; it is never read past `MAX_FILE_BYTES` + 1 bytes;
- control characters anywhere, comments included: C0 but tab, LF and CR; DEL; C1; lone surrogates and
  the non-characters U+FFFE, U+FFFF;
- more than one document; explicit tags (`!!float`, `!!binary`, `!thing`);
- while the YAML is composed, before a Python object is built: more than `MAX_DEPTH` levels of nesting,
  more than `MAX_ALIASES` aliases, more than `MAX_NODES` nodes (an alias counts as the whole node it
  names, so an alias bomb is refused as its count grows, long before it could expand), an alias inside
  the node it names (a cycle), a scalar longer than `MAX_SCALAR_CHARS` (a number longer than
  `MAX_NUMBER_CHARS`), and a list or mapping as a mapping key;
- duplicate keys in a mapping (PyYAML silently keeps the last one).

`load_file(path)` and `load_text(text)` give the data; `read_text`, `compose` and `construct` are their
steps, for a caller that also wants the node tree (line numbers). `one_line` and `short_repr` bound and
escape text for messages.
"""

from __future__ import annotations

import os
import re
import reprlib
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from yaml.events import AliasEvent, MappingStartEvent, ScalarEvent, SequenceStartEvent
from yaml.nodes import MappingNode, ScalarNode

MAX_FILE_BYTES = 1 << 20  # 1 MiB
MAX_NODES = 100_000  # scalars, lists and mappings, aliases counted as what they name
MAX_ALIASES = 1_000
MAX_DEPTH = 32  # levels of nested lists and mappings (the top level is 1)
MAX_SCALAR_CHARS = 10_000
MAX_NUMBER_CHARS = 100  # an int or float scalar
MAX_MESSAGE_CHARS = 300  # every message of a SafeYamlError, and every line `one_line` gives by default

_INT_TAG = "tag:yaml.org,2002:int"
_FLOAT_TAG = "tag:yaml.org,2002:float"


@dataclass(frozen=True)
class YamlLimits:
    max_bytes: int = MAX_FILE_BYTES
    max_nodes: int = MAX_NODES
    max_aliases: int = MAX_ALIASES
    max_depth: int = MAX_DEPTH
    max_scalar_chars: int = MAX_SCALAR_CHARS
    max_number_chars: int = MAX_NUMBER_CHARS


DEFAULT_LIMITS = YamlLimits()


class SafeYamlError(ValueError):
    """Refused YAML. `message` is one line of at most MAX_MESSAGE_CHARS; `line`, `column` are 1-based or None.
    `str()` is "line L, column C: message" (what is known of them)."""

    def __init__(self, message: str, line: int | None = None, column: int | None = None):
        self.message = one_line(message)
        self.line = line
        self.column = column if line is not None else None
        where = "" if line is None else f"line {line}" + ("" if column is None else f", column {column}")
        super().__init__(f"{where}: {self.message}" if where else self.message)


# ---------------------------------------------------------------------------------------------------
# Messages: one line, bounded, control characters escaped


# Everything that is not printable or that str.splitlines() would break a line at.
_UNPRINTABLE = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\ud800-\udfff\ufffe\uffff]")


def _escape(match: re.Match) -> str:
    c = match.group()
    known = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}
    if c in known:
        return known[c]
    code = ord(c)
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


def one_line(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """`text` as one line of at most `limit` characters: control characters and line breaks escaped
    (repr-style: \\n, \\x07, \\u2028), the end cut off with '...' if it is too long."""
    text = str(text)
    if len(text) > 4 * limit:  # escaping at most quadruples a character: never work on more than needed
        text = text[: 4 * limit]
        cut = True
    else:
        cut = False
    text = _UNPRINTABLE.sub(_escape, text)
    if cut or len(text) > limit:
        text = text[: max(limit - 3, 0)] + "..."
    return text


_REPR = reprlib.Repr()
_REPR.maxstring = 60
_REPR.maxother = 60
_REPR.maxlong = 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxset = _REPR.maxdict = 4
_REPR.maxlevel = 3


def short_repr(value: Any, limit: int = 80) -> str:
    """repr(value), bounded: long strings and containers elided with '...', control characters escaped."""
    try:
        text = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a repr that fails (e.g. an int too long to print) still gets a name
        text = f"<{type(value).__name__}>"
    return one_line(text, limit)


def bounded_path(path: str | os.PathLike, limit: int = 120) -> str:
    """A file name for a message: escaped, and at most `limit` characters (its middle elided)."""
    text = one_line(str(path), 10 * limit)
    if len(text) <= limit:
        return text
    head = limit // 3
    return text[:head] + "..." + text[len(text) - (limit - head - 3) :]


# ---------------------------------------------------------------------------------------------------
# Reading


def read_text(path: str | os.PathLike, max_bytes: int = MAX_FILE_BYTES, what: str = "file") -> str:
    """The UTF-8 text of a regular file of at most `max_bytes` bytes, read without ever reading more than
    max_bytes + 1 bytes, and without blocking on a FIFO. Raises SafeYamlError ("no such {what}", ...)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except FileNotFoundError:
        raise SafeYamlError(f"no such {what}") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the name
        raise SafeYamlError(f"cannot open the {what}: {_os_reason(exc)}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
            raise SafeYamlError(f"the {what} is {kind}, not a regular file")
        chunks, size = [], 0
        while size <= max_bytes:
            chunk = os.read(fd, max_bytes + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise SafeYamlError(f"cannot read the {what}: {_os_reason(exc)}") from None
    finally:
        os.close(fd)
    if size > max_bytes:
        raise SafeYamlError(f"the {what} is larger than the limit of {_bytes(max_bytes)}")
    data = b"".join(chunks)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise SafeYamlError(
            f"the {what} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})", line, column
        ) from None


def _os_reason(exc: Exception) -> str:
    return getattr(exc, "strerror", None) or type(exc).__name__


def _bytes(n: int) -> str:
    return f"{n // (1 << 20)} MiB ({n:,} bytes)" if n % (1 << 20) == 0 else f"{n:,} bytes"


# The characters YAML text may hold: tab, LF, CR, printable ASCII, and printable Unicode less C1 (PyYAML's
# own set admits NEL, U+0085, which is a line break to str.splitlines).
_NOT_TEXT = re.compile("[^\t\n\r\x20-\x7e\xa0-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def check_text(text: str, max_bytes: int = MAX_FILE_BYTES) -> None:
    """Refuse text that is too long or holds a control character (with its line and column)."""
    if not isinstance(text, str):
        raise SafeYamlError(f"expected text, got {type(text).__name__}")
    if len(text) > max_bytes or len(text.encode("utf-8", "surrogatepass")) > max_bytes:
        raise SafeYamlError(f"the text is larger than the limit of {_bytes(max_bytes)}")
    bad = _NOT_TEXT.search(text)
    if bad is not None:
        pos = bad.start()
        line = text.count("\n", 0, pos) + 1
        column = pos - (text.rfind("\n", 0, pos) + 1) + 1
        c = bad.group()
        raise SafeYamlError(
            f"control character {one_line(repr(c))} (U+{ord(c):04X}) is not allowed, not even in a comment; "
            "the file must be plain text",
            line,
            column,
        )


# ---------------------------------------------------------------------------------------------------
# Composing with caps, constructing with duplicate-key refusal


class _LimitError(yaml.MarkedYAMLError):
    """A cap or rule of this module, raised inside PyYAML's composer; becomes a SafeYamlError as is."""


class _SafeLoader(yaml.SafeLoader):
    """PyYAML's safe loader with the caps of this module counted while the node tree is composed."""

    limits: YamlLimits = DEFAULT_LIMITS

    def __init__(self, text: str, limits: YamlLimits = DEFAULT_LIMITS):
        super().__init__(text)
        self.limits = limits
        self._nodes = 0
        self._aliases = 0
        self._depth = 0
        self._heights: list[int] = []  # per open node: the height of its tallest child so far
        self._open_anchors: set[str] = set()
        self._anchor_info: dict[str, tuple[int, int]] = {}  # anchor -> (nodes, height) of what it names

    def _refuse(self, message: str, mark) -> None:
        raise _LimitError(None, None, message, mark)

    def _count(self, nodes: int, mark) -> None:
        self._nodes += nodes
        if self._nodes > self.limits.max_nodes:
            self._refuse(
                f"more than {self.limits.max_nodes:,} YAML nodes (aliases count as the whole node they name)",
                mark,
            )

    def _tall(self, height: int, mark) -> None:
        if self._depth + height > self.limits.max_depth:
            self._refuse(f"nested more than {self.limits.max_depth} levels deep", mark)
        if self._heights:
            self._heights[-1] = max(self._heights[-1], height)

    def compose_node(self, parent, index):
        is_key = isinstance(parent, MappingNode) and index is None
        if self.check_event(AliasEvent):
            event = self.peek_event()
            self._aliases += 1
            if self._aliases > self.limits.max_aliases:
                self._refuse(f"more than {self.limits.max_aliases:,} YAML aliases", event.start_mark)
            if event.anchor in self._open_anchors:
                self._refuse(
                    f"alias *{one_line(event.anchor, 40)} is inside the node it names (a cycle)", event.start_mark
                )
            info = self._anchor_info.get(event.anchor)
            if info is not None:
                self._count(info[0], event.start_mark)
                self._tall(info[1], event.start_mark)
            node = super().compose_node(parent, index)  # PyYAML's refusal of an undefined alias
            if is_key and not isinstance(node, ScalarNode):
                self._refuse("a list or mapping cannot be a mapping key (keys must be plain values)", event.start_mark)
            return node
        event = self.peek_event()
        mark = event.start_mark
        if getattr(event, "tag", None) not in (None, "!"):
            self._refuse(f"YAML tags are not allowed (found {one_line(event.tag, 40)})", mark)
        if is_key and isinstance(event, (SequenceStartEvent, MappingStartEvent)):
            self._refuse("a list or mapping cannot be a mapping key (keys must be plain values)", mark)
        if isinstance(event, ScalarEvent):
            self._check_scalar(event)
        self._count(1, mark)
        self._depth += 1
        if self._depth > self.limits.max_depth:
            self._refuse(f"nested more than {self.limits.max_depth} levels deep", mark)
        anchor = event.anchor
        if anchor is not None:
            self._open_anchors.add(anchor)
        nodes_before = self._nodes
        self._heights.append(0)
        node = super().compose_node(parent, index)
        height = self._heights.pop() + 1
        self._depth -= 1
        if self._heights:
            self._heights[-1] = max(self._heights[-1], height)
        if anchor is not None:
            self._open_anchors.discard(anchor)
            self._anchor_info[anchor] = (self._nodes - nodes_before + 1, height)
        return node

    def _check_scalar(self, event: ScalarEvent) -> None:
        value = event.value
        if len(value) > self.limits.max_scalar_chars:
            self._refuse(
                f"a value of {len(value):,} characters; at most {self.limits.max_scalar_chars:,}", event.start_mark
            )
        if len(value) > self.limits.max_number_chars and event.implicit[0]:
            tag = self.resolve(ScalarNode, value, event.implicit)
            if tag in (_INT_TAG, _FLOAT_TAG):
                self._refuse(
                    f"a number of {len(value):,} characters; at most {self.limits.max_number_chars}", event.start_mark
                )

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep=deep)
        except yaml.YAMLError:
            raise
        except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:  # e.g. a timestamp 2001-13-45
            raise _LimitError(
                None,
                None,
                f"cannot read the value {short_repr(node.value if isinstance(node, ScalarNode) else '')}: "
                f"{one_line(str(exc), 100)}",
                node.start_mark,
            ) from None


def _construct_mapping(loader: _SafeLoader, node: MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            first = seen.get(key)
        except TypeError:  # unhashable: the composer refuses these, but be sure
            raise _LimitError(None, None, "a mapping key must be a plain value", key_node.start_mark) from None
        if first is not None:
            raise _LimitError(
                None, None, f"duplicate key {short_repr(key)} (first at line {first})", key_node.start_mark
            )
        seen[key] = key_node.start_mark.line + 1
    return loader.construct_mapping(node, deep=deep)


_SafeLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _translate(run: Callable[[], Any]) -> Any:
    """Run a PyYAML step; every way it can fail becomes one SafeYamlError."""
    try:
        return run()
    except _LimitError as exc:
        mark = exc.problem_mark
        raise SafeYamlError(exc.problem or "refused", *_line_col(mark)) from None
    except yaml.composer.ComposerError as exc:
        if exc.context == "expected a single document in the stream":
            raise SafeYamlError("more than one YAML document; expected one", *_line_col(exc.problem_mark)) from None
        mark = exc.problem_mark or exc.context_mark
        raise SafeYamlError(f"YAML error: {exc.problem or exc.context}", *_line_col(mark)) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        what = exc.problem or exc.context or "invalid YAML"
        raise SafeYamlError(f"YAML syntax error: {what}", *_line_col(mark)) from None
    except yaml.YAMLError as exc:
        raise SafeYamlError(f"YAML syntax error: {exc}") from None
    except RecursionError:
        raise SafeYamlError("nested too deeply") from None
    except MemoryError:
        raise SafeYamlError("too large to read") from None
    except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:
        raise SafeYamlError(f"cannot read the YAML: {exc}") from None


def _line_col(mark) -> tuple[int | None, int | None]:
    return (mark.line + 1, mark.column + 1) if mark is not None else (None, None)


def compose(text: str, limits: YamlLimits = DEFAULT_LIMITS) -> yaml.Node | None:
    """The node tree of the one document of `text` (None for an empty stream), under the caps."""
    check_text(text, limits.max_bytes)
    loader = _SafeLoader(text, limits)
    try:
        return _translate(loader.get_single_node)
    finally:
        loader.dispose()


def construct(node: yaml.Node | None) -> Any:
    """The Python data of a node tree from `compose`; duplicate keys and unreadable values refused."""
    if node is None:
        return None
    loader = _SafeLoader("")
    try:
        return _translate(lambda: loader.construct_document(node))
    finally:
        loader.dispose()


def load_text(text: str, limits: YamlLimits = DEFAULT_LIMITS) -> Any:
    """The data of YAML text (None when empty), under the caps. Raises SafeYamlError."""
    return construct(compose(text, limits))


def load_file(path: str | os.PathLike | Path, limits: YamlLimits = DEFAULT_LIMITS, what: str = "file") -> Any:
    """The data of a YAML file (None when empty), read and loaded under the caps. Raises SafeYamlError."""
    return load_text(read_text(path, limits.max_bytes, what), limits)
