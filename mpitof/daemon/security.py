"""Who may talk to the daemon, and where it may write.

* On the Unix socket the kernel tells who connected (``SO_PEERCRED``: pid, uid,
  gid, and ``SO_PEERGROUPS``: the supplementary groups, both as they were at
  ``connect()`` time, so a pid reused since cannot lend its groups).  The caller is
  let in when its uid is 0 or the daemon's, or when the allowed group is among its
  groups (primary and supplementary).  The socket file's
  mode (0660) and group do the same job at ``connect()`` time; the check here also
  holds when the directory or mode is looser than it should be.
* Over TCP every request must carry ``Authorization: Bearer <token>``; the token
  comes from a file that others cannot read.
* Output paths from requests must resolve (symlinks included) inside the data root,
  outside the state directory and outside hidden directories; ``..`` components,
  absolute paths elsewhere, symlink loops and names longer than the file system
  allows are refused.
"""

from __future__ import annotations

import dataclasses
import errno
import grp
import hmac
import os
import socket
import stat
import struct
from pathlib import Path, PurePosixPath

from mpitof.errors import ConfigError, DaemonError

#: File name endings accepted for sweep files.
SWEEP_SUFFIXES = (".h5", ".hdf5", ".nxs")
#: Longest relative path accepted, characters.
MAX_PATH_CHARS = 1024
#: Bytes of a file name kept free for the suffix of a rewrite's temporary copy
#: (``<name>.tmp-detach-<pid>``).
TEMPORARY_SUFFIX_BYTES = 24
#: ``SO_PEERGROUPS`` on Linux, where the socket module has no constant for it.
SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)
#: Most supplementary groups a peer can have (Linux ``NGROUPS_MAX``).
_NGROUPS_MAX = 65_536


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
        Its primary and supplementary group ids (``SO_PEERGROUPS``, also from
        ``connect()`` time).
    """

    pid: int
    uid: int
    gid: int
    groups: frozenset[int]


def peer_credentials(sock: socket.socket) -> Peer | None:
    """The :class:`Peer` of a connected ``AF_UNIX`` socket, or None where the platform
    has no ``SO_PEERCRED``.

    Raises
    ------
    OSError
        If the kernel does not give the credentials or the groups.
    """
    option = getattr(socket, "SO_PEERCRED", None)
    if option is None:
        return None
    raw = sock.getsockopt(socket.SOL_SOCKET, option, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    try:
        groups = peer_groups(sock)
    except OSError as exc:
        if exc.errno not in (errno.ENOPROTOOPT, errno.EINVAL):
            raise
        groups = _user_groups(uid, gid)  # a kernel before 4.13: the user's groups, by uid (never by pid)
    return Peer(pid=pid, uid=uid, gid=gid, groups=frozenset({gid, *groups}))


def _user_groups(uid: int, gid: int) -> set[int]:
    import pwd

    try:
        return set(os.getgrouplist(pwd.getpwuid(uid).pw_name, gid))
    except (KeyError, OSError):
        return set()


def peer_groups(sock: socket.socket) -> set[int]:
    """The supplementary groups of the process at the other end of ``sock``, as they
    were when it connected (``SO_PEERGROUPS``, Linux 4.13 and later).

    The kernel answers ``ERANGE`` when the buffer is too small for the peer's groups
    and says how large it must be; the call is then made again with that size
    (through libc, since Python's ``getsockopt`` takes at most 1024 bytes).

    Raises
    ------
    OSError
        If the option is not supported, or the groups cannot be read.
    """
    size = struct.calcsize("I")
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, 1024)
    except OSError as exc:
        if exc.errno != errno.ERANGE:
            raise
        raw = _peer_groups_libc(sock.fileno())
    n = len(raw) // size
    return set(struct.unpack(f"{n}I", raw[: n * size]))


def _peer_groups_libc(fd: int) -> bytes:
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    length = ctypes.c_uint32(4096)
    for _ in range(8):  # the peer's groups are fixed; two rounds always suffice
        buf = ctypes.create_string_buffer(length.value)
        if libc.getsockopt(fd, socket.SOL_SOCKET, SO_PEERGROUPS, buf, ctypes.byref(length)) == 0:
            return buf.raw[: length.value]
        err = ctypes.get_errno()
        if err != errno.ERANGE or length.value > _NGROUPS_MAX * 4:
            raise OSError(err, os.strerror(err))
    raise OSError(errno.ERANGE, "SO_PEERGROUPS: the group list keeps growing")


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


def resolve_output_path(
    data_root: Path, requested: str, *, directory: bool = False, reserved: tuple[Path, ...] = ()
) -> Path:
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
    reserved : tuple of Path
        Directories a request may not write into (the daemon's state directory).

    Returns
    -------
    Path
        The absolute path, every symlink resolved, inside ``data_root``.

    Raises
    ------
    DaemonError
        ``path_refused`` (403), for an empty path, a NUL byte, a ``..`` component, a
        hidden directory, a name longer than the file system allows, a symlink loop,
        a path (or a symlink on the way) leading outside the data root or into a
        reserved directory, or a wrong file name ending.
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
    _check_names(root, candidate, text, directory=directory)
    try:
        _refuse_loops(candidate)
        resolved = candidate.resolve(strict=False)
    except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop (Python < 3.13)
        why = "a symlink loop" if isinstance(exc, RuntimeError) or exc.errno == errno.ELOOP else str(exc)
        raise path_refused(f"the output path {text!r} cannot be resolved: {why}") from None
    if resolved != root and not resolved.is_relative_to(root):
        raise path_refused(f"the output path {text!r} resolves outside the data root {root}")
    for place in reserved:
        if resolved == place or resolved.is_relative_to(place):
            raise path_refused(f"the output path {text!r} lies in the daemon's state directory {place}")
    hidden = [part for part in resolved.relative_to(root).parts[: None if directory else -1] if part.startswith(".")]
    if hidden:
        raise path_refused(
            f"the output path {text!r} lies in the hidden directory {hidden[0]!r}; the daemon keeps its own "
            "files there and never looks for sweeps in hidden directories"
        )
    if not directory:
        if resolved == root:
            raise path_refused(f"the output path {text!r} names the data root, not a file")
        if resolved.suffix.lower() not in SWEEP_SUFFIXES:
            raise path_refused(
                f"the output file {text!r} must end in {', '.join(SWEEP_SUFFIXES)} "
                "(or end in '/' for an auto-numbered file in that directory)"
            )
    return resolved


def _refuse_loops(candidate: Path) -> None:
    """Raise ``OSError(ELOOP)`` if the deepest existing part of ``candidate`` is a
    symlink loop (``Path.resolve`` does not say so on every Python version)."""
    probe = candidate
    while not os.path.lexists(probe):
        if probe.parent == probe:
            return
        probe = probe.parent
    try:
        os.stat(probe)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise
    return


def name_max(root: Path) -> int:
    """The longest file name (bytes) the file system of ``root`` allows (255 if unknown)."""
    try:
        return int(os.pathconf(root, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _check_names(root: Path, candidate: Path, text: str, *, directory: bool) -> None:
    """Refuse components longer than NAME_MAX, and a file name that leaves no room
    for the suffix of a rewrite's temporary copy."""
    limit = name_max(root)
    parts = candidate.parts
    for i, part in enumerate(parts):
        size = len(os.fsencode(part))
        last = i == len(parts) - 1 and not directory
        allowed = limit - TEMPORARY_SUFFIX_BYTES if last else limit
        if size > allowed:
            what = "file name" if last else "directory name"
            raise path_refused(
                f"the output path {text!r} has a {what} of {size} bytes; the file system allows at most "
                f"{allowed} here (NAME_MAX {limit}"
                + (f", less {TEMPORARY_SUFFIX_BYTES} for the temporary copy of a rewrite)" if last else ")")
            )


def relative_to_root(data_root: Path, path: Path) -> str:
    """``path`` relative to the data root, as the API shows it."""
    try:
        return str(Path(path).relative_to(data_root))
    except ValueError:
        return str(path)
