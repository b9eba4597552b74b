"""Paths out of text that leaves the machine: :func:`redact_paths` replaces every absolute path,
URL and remote reference by the file's own name.

Checkpoint metadata travels to every client (GetModelInfo); the trainer writes references
relative to named roots (training.provenance), and this is the second line of defence for what a
file from elsewhere holds. A path runs up to the delimiter its text uses: the closing quote of a
quoted span (shell quoting, JSON strings, the whole value), else the first space not followed by
more of the path (a component ending in a separator) or by a flag. JSON containers are redacted
string by string, so they stay JSON. What counts as a path: docs/model.md §4.
"""

from __future__ import annotations

import json
import re

__all__ = ["ABSOLUTE_PATH", "HOME", "REDACTED", "redact_paths"]

# What replaces a reference whose last component would name a host, a bucket or nothing.
REDACTED = "<redacted>"
# What replaces a home folder (/home/bob, C:\Users\bob, ~bob): its last component is a user name.
HOME = "~"

_SEP = r"(?:[/\\]++)"  # one separator, or several: escaped text doubles a backslash
_CHAR = r"""[^\s/\\"'`<>|;&]"""
# shlex.join writes an apostrophe inside a single-quoted path as '"'"'.
_COMP = rf"""(?:(?:{_CHAR}|'"'"')++)"""
# A folder name may hold spaces when more of the path follows it; a flag (-x) never continues one.
_INNER = rf"{_COMP}(?: ++(?!-){_COMP})*+"
_TAIL = rf"(?:{_INNER}{_SEP})*+{_COMP}?"
_SCHEME = r"[A-Za-z][A-Za-z0-9+.\-]*+://"
_USER_HOST = r"[\w.\-]++@[\w.\-]++:(?=[~/\\\w.])"
# Where a path begins (in a quoted span the span itself bounds it).
_HEAD = rf"(?:{_SCHEME}|{_USER_HOST}|~[\w.\-]*+(?=[/\\])|[A-Za-z]:(?=[/\\])|\.\.(?=[/\\])|(?=[/\\]))"
_NOT_IN_WORD = r"(?<![\w.~/\\])"
_PATTERNS = (
    rf"(?<=')(?:{_HEAD})(?:[^'\n]|'\"'\"')*+",  # '...' (shell)
    rf'(?<=")(?:{_HEAD})[^"\n]*+',  # "..."
    rf"^(?:{_HEAD})[^\n]*+",  # a value that begins with a path: the value is the path
    rf"(?<![\w.+\-]){_SCHEME}[^\s/\\\"'`<>|;&]*+(?:{_SEP}{_TAIL})?",  # URL
    rf"(?<![\w.@\-]){_USER_HOST}(?:~[\w.\-]*+)?(?:{_SEP})?{_TAIL}",  # scp's user@host:path
    rf"{_NOT_IN_WORD}(?:~[\w.\-]*+|[A-Za-z]:|\.\.){_SEP}{_TAIL}",  # ~/, ~user/, C:\, ../
    # /a/b, \\host\share: two components at least, so that units (m/s) and ratios (1/2) stay;
    # after an escaped newline or tab (\n/home/...) too.
    rf"(?:{_NOT_IN_WORD}|(?<=\\[nrt])){_SEP}(?:{_INNER}{_SEP})++{_COMP}?",
)
# Every path form redact_paths replaces (a checker can search for what it missed).
ABSOLUTE_PATH = re.compile("|".join(_PATTERNS))
_HOMES = ("home", "users")


def _components(path: str) -> list[str]:
    return [c for c in re.split(r"[/\\]+", path) if c]


def _replacement(path: str) -> str:
    """What one matched path becomes: its last component, HOME or REDACTED; or the path itself
    when it names nothing of the machine (``/data``, ``C:\\``)."""
    hidden_host = False
    if (m := re.match(_SCHEME, path)) is not None:
        rest = path[m.end():]
        cut = re.search(r"[/\\]", rest)
        path, hidden_host = (rest[cut.start():] if cut else ""), True
        path = re.split(r"[?#]", path, maxsplit=1)[0]
    elif (m := re.match(_USER_HOST, path)) is not None:
        path, hidden_host = path[m.end():], True
    elif re.match(r"[/\\]{2}", path):  # UNC: \\host\share\...
        comps = _components(path)
        if len(comps) < 2:
            return REDACTED
        path = "/".join(comps[1:])
    comps = _components(path)
    if comps and re.fullmatch(r"[A-Za-z]:", comps[0]):
        comps = comps[1:]
    named = [c for c in comps if c != ".."]
    if not named:
        return REDACTED if hidden_host or comps else path
    if (len(named) == 2 and named[0].lower() in _HOMES) or named == ["root"] or (
            len(named) == 1 and named[0].startswith("~")):
        return HOME
    if path.startswith(("/", "\\")) and len(comps) < 2 and not hidden_host:
        return path  # /data: a single top-level name is no machine's layout
    return named[-1]


def _redact_text(text: str) -> str:
    return ABSOLUTE_PATH.sub(lambda m: _replacement(m.group(0)), text)


def _redact_tree(value, changed: list[bool]):
    if isinstance(value, str):
        out = _redact_text(value)
        if out != value:
            changed[0] = True
        return out
    if isinstance(value, list):
        return [_redact_tree(v, changed) for v in value]
    if isinstance(value, dict):
        return {_redact_tree(k, changed): _redact_tree(v, changed) for k, v in value.items()}
    return value


def redact_paths(text: str) -> str:
    """``text`` with every absolute path, URL and ``user@host:`` reference replaced by its last
    component (a home folder by ``~``, a bare host by ``<redacted>``): checkpoint metadata travels
    to every client (GetModelInfo) and must not tell them the training machine's folders, user or
    host names; the file names that remain still say which run it was."""
    if text.lstrip()[:1] in ("{", "["):
        try:
            tree = json.loads(text)
            changed = [False]
            redacted = _redact_tree(tree, changed)
        except (ValueError, RecursionError):
            pass  # not JSON (or too deep to walk): redacted as text below
        else:
            if not changed[0]:
                return text
            return json.dumps(redacted, ensure_ascii=text.isascii())
    return _redact_text(text)
