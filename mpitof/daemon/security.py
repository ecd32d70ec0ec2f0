"""Who may talk to the daemon, and where it may write.

* On the Unix socket the kernel tells who connected (``SO_PEERCRED``: pid, uid,
  gid).  The caller is let in when its uid is 0 or the daemon's, or when the
  allowed group is among its groups (primary and supplementary).  The socket file's
  mode (0660) and group do the same job at ``connect()`` time; the check here also
  holds when the directory or mode is looser than it should be.
* Over TCP every request must carry ``Authorization: Bearer <token>``; the token
  comes from a file that others cannot read.
* Output paths from requests must resolve (symlinks included) inside the data root;
  ``..`` components and absolute paths elsewhere are refused.
"""

from __future__ import annotations

import dataclasses
import grp
import hmac
import os
import pwd
import socket
import stat
import struct
from pathlib import Path, PurePosixPath

from mpitof.errors import ConfigError, DaemonError

#: File name endings accepted for sweep files.
SWEEP_SUFFIXES = (".h5", ".hdf5", ".nxs")
#: Longest relative path accepted, characters.
MAX_PATH_CHARS = 1024


def path_refused(message: str) -> DaemonError:
    """The refusal of an output path (HTTP 403, code ``path_refused``)."""
    return DaemonError(message, status_code=403, code="path_refused")


@dataclasses.dataclass(frozen=True)
class Peer:
    """The process at the other end of a Unix-socket connection.

    Attributes
    ----------
    pid, uid, gid : int
        From ``SO_PEERCRED`` (the credentials at ``connect()`` time).
    groups : frozenset of int
        Its primary and supplementary group ids.
    """

    pid: int
    uid: int
    gid: int
    groups: frozenset[int]


def peer_credentials(sock: socket.socket) -> Peer | None:
    """The :class:`Peer` of a connected ``AF_UNIX`` socket, or None where the platform
    has no ``SO_PEERCRED``."""
    option = getattr(socket, "SO_PEERCRED", None)
    if option is None:
        return None
    raw = sock.getsockopt(socket.SOL_SOCKET, option, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return Peer(pid=pid, uid=uid, gid=gid, groups=frozenset({gid, *_supplementary_groups(pid, uid, gid)}))


def _supplementary_groups(pid: int, uid: int, gid: int) -> set[int]:
    """The groups of process ``pid`` from ``/proc``, else those of user ``uid``."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Groups:"):
                    return {int(g) for g in line.split()[1:]}
    except OSError:
        pass
    try:
        return set(os.getgrouplist(pwd.getpwuid(uid).pw_name, gid))
    except (KeyError, OSError):
        return set()


def resolve_group(name: str | None) -> int:
    """The gid of ``[daemon] allowed_group`` (a name or a number); unset means the
    daemon user's primary group.

    Raises
    ------
    ConfigError
        If no such group exists.
    """
    if name is None:
        return os.getgid()
    text = str(name).strip()
    if text.isdigit():
        return int(text)
    try:
        return grp.getgrnam(text).gr_gid
    except KeyError:
        raise ConfigError(f"[daemon] allowed_group: no group named {text!r} on this system") from None


class PeerPolicy:
    """Whether a Unix-socket peer may use the API.

    Parameters
    ----------
    allowed_gid : int
        Members of this group are let in.
    daemon_uid : int, optional
        The daemon's own uid (default: the current process's).
    """

    def __init__(self, allowed_gid: int, daemon_uid: int | None = None):
        self.allowed_gid = int(allowed_gid)
        self.daemon_uid = os.getuid() if daemon_uid is None else int(daemon_uid)

    def allows(self, peer: Peer) -> bool:
        """True for root, the daemon's user and members of the allowed group."""
        return peer.uid == 0 or peer.uid == self.daemon_uid or self.allowed_gid in peer.groups

    def describe(self) -> str:
        """The rule in words, for the refusal message."""
        try:
            group = grp.getgrgid(self.allowed_gid).gr_name
        except KeyError:
            group = str(self.allowed_gid)
        return f"root, uid {self.daemon_uid} or members of group {group!r}"


def read_token(path: Path) -> str:
    """Read the TCP bearer token from ``path``.

    Raises
    ------
    ConfigError
        If the file is missing, readable or writable by others, or holds fewer
        than 16 characters.
    """
    path = Path(path)
    try:
        info = path.stat()
        text = path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise ConfigError(f"[daemon] tcp_token_file: cannot read {path}: {exc.strerror}") from None
    if info.st_mode & (stat.S_IROTH | stat.S_IWOTH):
        raise ConfigError(
            f"[daemon] tcp_token_file: {path} is accessible by others (mode {stat.S_IMODE(info.st_mode):o}); "
            "chmod 600 or 640 it"
        )
    if len(text) < 16:
        raise ConfigError(f"[daemon] tcp_token_file: {path} holds a token of {len(text)} characters; use at least 16")
    return text


def token_matches(header: str | None, token: str) -> bool:
    """Whether an ``Authorization`` header carries ``Bearer <token>`` (constant-time compare)."""
    if not header:
        return False
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(value.strip().encode(), token.encode())


def resolve_output_path(data_root: Path, requested: str, *, directory: bool = False) -> Path:
    """Resolve a path from a request inside the data root.

    Parameters
    ----------
    data_root : Path
        The absolute, resolved data root.
    requested : str
        Relative to the data root (or absolute, if it lies inside it).
    directory : bool
        True when ``requested`` names a directory (for auto-numbered files); else
        it must name a sweep file ending in one of :data:`SWEEP_SUFFIXES`.

    Returns
    -------
    Path
        The absolute path, every symlink resolved, inside ``data_root``.

    Raises
    ------
    DaemonError
        ``path_refused`` (403), for an empty path, a NUL byte, a ``..`` component, a path (or a symlink
        on the way) leading outside the data root, or a wrong file name ending.
    """
    text = str(requested)
    if not text.strip():
        raise path_refused("the output path is empty")
    if "\0" in text:
        raise path_refused("the output path contains a NUL byte")
    if len(text) > MAX_PATH_CHARS:
        raise path_refused(f"the output path is longer than {MAX_PATH_CHARS} characters")
    pure = PurePosixPath(text)
    if ".." in pure.parts:
        raise path_refused(f"the output path {text!r} contains '..'; give a path inside the data root")
    root = Path(data_root)
    candidate = Path(pure) if pure.is_absolute() else root / pure
    resolved = candidate.resolve(strict=False)
    if resolved != root and not resolved.is_relative_to(root):
        raise path_refused(f"the output path {text!r} resolves outside the data root {root}")
    if not directory:
        if resolved == root:
            raise path_refused(f"the output path {text!r} names the data root, not a file")
        if resolved.suffix.lower() not in SWEEP_SUFFIXES:
            raise path_refused(
                f"the output file {text!r} must end in {', '.join(SWEEP_SUFFIXES)} "
                "(or end in '/' for an auto-numbered file in that directory)"
            )
    return resolved


def relative_to_root(data_root: Path, path: Path) -> str:
    """``path`` relative to the data root, as the API shows it."""
    try:
        return str(Path(path).relative_to(data_root))
    except ValueError:
        return str(path)
