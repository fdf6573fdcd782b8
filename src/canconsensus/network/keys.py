"""SecOC key files: one AES-128 key per sending node, in a small TOML file.

Format (version 1)::

    # canconsensus SecOC keys: secret, keep this file mode 0600
    format = "canconsensus-secoc-keys"
    version = 1

    [keys]
    plant = "2b7e151628aed2a6abf7158809cf4f3c"
    leader = "..."
    follower_1 = "..."

``format`` and ``version`` are required and must be exactly these; ``[keys]`` maps each
node name (letters, digits, ``_`` and ``-``: a TOML bare key) to its key as 32 hex
digits, either case. No other top-level keys are allowed.

:func:`write_key_file` writes the file under a temporary name opened with
``O_CREAT | O_EXCL`` and mode 0600 and renames it into place, so it is never readable
by anyone else, not even half-written. :func:`load_key_file` reads it; every problem is
a one-line :class:`~canconsensus.errors.KeyFileError` naming the file (and the key and
its line where it can), never echoing key material. A file that group or others may
access at all (mode & 0o077, as ssh judges private keys) still loads, but is logged as a
warning on this module's logger naming the file and its mode, and the ring's
:attr:`KeyRing.too_open` is True (a log record rather than ``warnings.warn``, which
pytest's ``filterwarnings = error`` would turn into a failure of every caller's test).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import secrets
import stat
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path

from canconsensus.consensus.roles import sending_nodes
from canconsensus.errors import KeyFileError, ParameterError
from canconsensus.files import loads_toml

__all__ = [
    "KEY_BYTES",
    "KEY_FILE_FORMAT",
    "KEY_FILE_VERSION",
    "KeyRing",
    "generate_keys",
    "load_key_file",
    "load_run_keys",
    "write_key_file",
]

LOG = logging.getLogger(__name__)

KEY_FILE_FORMAT = "canconsensus-secoc-keys"
KEY_FILE_VERSION = 1
#: Bytes of one key (AES-128).
KEY_BYTES = 16

_NAME = re.compile(r"[A-Za-z0-9_-]+\Z")
_HEX = re.compile(r"[0-9a-fA-F]*\Z")
_TOP_KEYS = ("format", "version", "keys")


def _is_name(name: object) -> bool:
    return isinstance(name, str) and _NAME.match(name) is not None


class KeyRing:
    """The keys of a network's sending nodes, by node name.

    Attributes:
        source: the file the keys came from (None: made in memory).
        mode: that file's permission bits when it was read (None: not from a file).

    repr shows the node names, never a key; ``key_for`` is the one way to a key.
    """

    __slots__ = ("_keys", "mode", "source")

    def __init__(self, keys: Mapping[str, bytes], source: str | os.PathLike[str] | None = None,
                 mode: int | None = None):
        checked: dict[str, bytes] = {}
        for name, key in keys.items():
            if not _is_name(name):
                raise ValueError(f"{name!r} is not a node name (letters, digits, _ and -)")
            if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
                raise ValueError(f"the key of {name} must be {KEY_BYTES} bytes")
            checked[name] = bytes(key)
        self._keys = checked
        self.source = None if source is None else str(source)
        self.mode = mode

    @property
    def names(self) -> tuple[str, ...]:
        """The nodes that have a key, in file order."""
        return tuple(self._keys)

    @property
    def too_open(self) -> bool:
        """Whether the file it came from let group or others in (mode & 0o077)."""
        return self.mode is not None and bool(self.mode & 0o077)

    def key_for(self, node: str) -> bytes:
        """The 16-byte key of ``node``; KeyFileError naming the node and the file if none."""
        try:
            return self._keys[node]
        except KeyError:
            where = self.source or "key ring"
            have = ", ".join(self._keys) or "none"
            raise KeyFileError(f"{where}: no key for node {node!r} (keys for: {have})") from None

    def keys_for(self, nodes: Iterable[str]) -> dict[str, bytes]:
        """``{node: key}`` for each of ``nodes`` (a receiver's senders), as
        ``SecocReceiver`` takes them; KeyFileError for the first node without a key."""
        return {node: self.key_for(node) for node in nodes}

    def __contains__(self, node: object) -> bool:
        return node in self._keys

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, KeyRing):
            return NotImplemented
        return self._keys == other._keys

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        names = ", ".join(self._keys)
        where = f", source={self.source!r}" if self.source else ""
        return f"{type(self).__name__}([{names}]{where}, keys hidden)"


def generate_keys(node_names: Iterable[str],
                  random_bytes: Callable[[int], bytes] | None = None) -> KeyRing:
    """A fresh key for each node.

    Args:
        node_names: the sending nodes (``plant``, ``leader``, ``follower_1``, ...).
        random_bytes: ``n -> n random bytes``; default ``os.urandom``. Pass a seeded
            source (``random.Random(1).randbytes``, ``numpy.random.default_rng(1).bytes``)
            only for reproducible tests: such keys are not secret.
    """
    draw = os.urandom if random_bytes is None else random_bytes
    keys: dict[str, bytes] = {}
    for name in node_names:
        if not _is_name(name):
            raise ParameterError(
                f"node_names: {name!r} is not a node name (letters, digits, _ and -)")
        if name in keys:
            raise ParameterError(f"node_names: {name} is named twice")
        key = draw(KEY_BYTES)
        if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
            raise ParameterError(f"random_bytes: asked for {KEY_BYTES} bytes, got {key!r:.20}")
        keys[name] = bytes(key)
    return KeyRing(keys)


def _render(keyring: KeyRing) -> str:
    lines = [
        "# canconsensus SecOC keys: secret, keep this file mode 0600",
        f'format = "{KEY_FILE_FORMAT}"',
        f"version = {KEY_FILE_VERSION}",
        "",
        "[keys]",
    ]
    lines += [f'{name} = "{keyring.key_for(name).hex()}"' for name in keyring.names]
    return "\n".join(lines) + "\n"


def write_key_file(path: str | os.PathLike[str], keyring: KeyRing, *,
                   overwrite: bool = False) -> None:
    """Write ``keyring`` to ``path`` with mode 0600, atomically.

    The text goes to a new temporary file beside ``path`` (``O_CREAT | O_EXCL``, mode
    0600 from its creation on), is synced, and is renamed over ``path``. An existing
    ``path`` is replaced only with ``overwrite=True`` (a symbolic link is replaced
    itself, its target is left alone). Errors are one-line KeyFileErrors.
    """
    target = Path(path)
    if target.is_dir():
        raise KeyFileError(f"{target}: is a folder, not a key file")
    if not overwrite and (target.exists() or target.is_symlink()):
        raise KeyFileError(f"{target}: already exists (not overwritten)")
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    data = _render(keyring).encode("ascii")
    try:
        fd = os.open(tmp, flags | getattr(os, "O_CLOEXEC", 0), 0o600)
    except OSError as exc:
        raise KeyFileError(f"{target}: cannot write: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), 0o600)  # the umask only takes bits away; make it exact
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise KeyFileError(f"{target}: cannot write: {exc.strerror or exc}") from None
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dir_fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


_KEY_LINE = re.compile(r"""\s*(?:"(?P<dq>[^"]*)"|'(?P<sq>[^']*)'|(?P<bare>[A-Za-z0-9_-]+))\s*=""")
_DOTTED_LINE = re.compile(
    r"""\s*keys\s*\.\s*(?:"(?P<dq>[^"]*)"|'(?P<sq>[^']*)'|(?P<bare>[A-Za-z0-9_-]+))\s*=""")
_TABLE_LINE = re.compile(r"\s*\[\s*([^\]]*?)\s*\]")


def _line_of(text: str, name: str) -> int | None:
    """The line (from 1) that gives the key ``name`` of ``[keys]``, if one plainly does."""
    table = ""
    for number, line in enumerate(text.splitlines(), start=1):
        header = _TABLE_LINE.match(line)
        if header:
            table = header.group(1)
            continue
        pattern = _KEY_LINE if table == "keys" else _DOTTED_LINE if table == "" else None
        match = pattern.match(line) if pattern else None
        if match and name in (match.group("dq"), match.group("sq"), match.group("bare")):
            return number
    return None


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _toml_type(value: object) -> str:
    names = {bool: "a boolean", int: "an integer", float: "a float", str: "a string",
             list: "an array", dict: "a table"}
    return names.get(type(value), f"a TOML {type(value).__name__}")


def _parse(text: str, source: str) -> dict[str, bytes]:
    raw = loads_toml(text, source, KeyFileError)
    for top in raw:
        if top not in _TOP_KEYS:
            raise KeyFileError(
                f"{source}: {_short(top)}: unknown key (a key file has format, version, keys)")
    fmt = raw.get("format")
    if fmt != KEY_FILE_FORMAT:
        got = "nothing" if fmt is None else _short(fmt)
        raise KeyFileError(f'{source}: format: must be "{KEY_FILE_FORMAT}", got {got}')
    version = raw.get("version")
    if isinstance(version, bool) or version != KEY_FILE_VERSION:
        got = "nothing" if version is None else _short(version)
        raise KeyFileError(f"{source}: version: must be {KEY_FILE_VERSION}, got {got}")
    table = raw.get("keys")
    if not isinstance(table, dict):
        got = "nothing" if table is None else _toml_type(table)
        raise KeyFileError(f"{source}: keys: must be a table of node = hex key, got {got}")
    keys: dict[str, bytes] = {}
    for name, value in table.items():
        line = _line_of(text, name)
        where = f"keys.{name}" if _is_name(name) else f"keys.{_short(name)}"
        if line is not None:
            where += f" (line {line})"
        if not _is_name(name):
            raise KeyFileError(
                f"{source}: {where}: not a node name (letters, digits, _ and -)")
        if not isinstance(value, str):
            raise KeyFileError(f"{source}: {where}: must be a string of {2 * KEY_BYTES} hex "
                               f"digits, got {_toml_type(value)}")
        if _HEX.match(value) is None:
            raise KeyFileError(f"{source}: {where}: holds a character that is not a hex digit")
        if len(value) != 2 * KEY_BYTES:
            raise KeyFileError(f"{source}: {where}: must be {2 * KEY_BYTES} hex digits (a "
                               f"{8 * KEY_BYTES}-bit key), got {len(value)}")
        keys[name] = bytes.fromhex(value)
    return keys


def load_key_file(path: str | os.PathLike[str]) -> KeyRing:
    """The key ring in ``path``; one-line KeyFileErrors for a missing, unreadable or
    malformed file. A file that group or others may access loads with a warning logged
    (file and mode) and ``KeyRing.too_open`` set."""
    source = str(path)
    if Path(path).is_dir():
        raise KeyFileError(f"{source}: is a folder, not a key file")
    try:
        with open(path, "rb") as fh:
            mode = stat.S_IMODE(os.fstat(fh.fileno()).st_mode)
            data = fh.read()
    except FileNotFoundError:
        raise KeyFileError(f"{source}: no such key file") from None
    except OSError as exc:
        raise KeyFileError(f"{source}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise KeyFileError(f"{source}: not a text file (not UTF-8)") from None
    ring = KeyRing(_parse(text, source), source=source, mode=mode)
    if ring.too_open:
        LOG.warning("%s: key file has mode %04o, so group or others may read it "
                    "(chmod 600 %s)", source, mode, source)
    return ring


def load_run_keys(path: str | os.PathLike[str], n_agents: int) -> dict[str, bytes]:
    """The keys of every node a run of ``n_agents`` agents signs with (plant, leader,
    followers), from the key file at ``path``; one-line KeyFileErrors."""
    return load_key_file(path).keys_for(sending_nodes(n_agents))
