"""What the machine has left: the memory this process may still use (no package imports).

Both the ``.dpomdp`` reader (:mod:`sb3_sigma.core.dpomdp`) and the size checks of runs
(:mod:`sb3_sigma.learning.footprint`) refuse what would not fit before allocating it.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Used by :func:`available_memory` when nothing about the machine can be read.
FALLBACK_AVAILABLE = 8 * 10**9

_UNLIMITED = 1 << 60  # cgroup v1 writes "no limit" as a huge number (2^63 rounded to pages)


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except (OSError, ValueError):
        return None
    return int(text) if text.isdigit() else None


def _stat(path: Path, key: str) -> int:
    """One counter of a cgroup's ``memory.stat`` (0 when absent)."""
    try:
        for line in path.read_text().splitlines():
            name, _, value = line.partition(" ")
            if name == key and value.strip().isdigit():
                return int(value)
    except OSError:
        pass
    return 0


def _cgroup_room(
    root: Path = Path("/sys/fs/cgroup"), membership: Path = Path("/proc/self/cgroup")
) -> int | None:
    """The smallest ``limit - usage`` over this process's memory cgroups (v2 ``memory.max`` and
    ``memory.current``, v1 ``memory.limit_in_bytes`` and ``memory.usage_in_bytes``; reclaimable
    inactive page cache not counted as used), at every level from its own group up to the root
    of the mounted hierarchy (inside a container only the root may be mounted). ``None`` when no
    limit is set or readable."""
    try:
        lines = membership.read_text().splitlines()
    except OSError:
        lines = []
    candidates: list[tuple[Path, str, str, str]] = []
    for line in lines:
        fields = line.split(":", 2)
        if len(fields) != 3:
            continue
        _, controllers, group = fields
        if controllers == "":  # v2: "0::/path"
            base, files = root, ("memory.max", "memory.current", "inactive_file")
        elif "memory" in controllers.split(","):  # v1: "4:memory:/path"
            base = root / "memory"
            files = ("memory.limit_in_bytes", "memory.usage_in_bytes", "total_inactive_file")
        else:
            continue
        parts = Path(group.strip().lstrip("/")).parts
        for depth in range(len(parts), -1, -1):
            candidates.append((base.joinpath(*parts[:depth]), *files))
    room = None
    for folder, limit_file, usage_file, inactive_key in candidates:
        limit = _read_int(folder / limit_file)  # v2 "max" reads as None
        if limit is None or limit >= _UNLIMITED:
            continue
        usage = _read_int(folder / usage_file) or 0
        usage -= min(usage, _stat(folder / "memory.stat", inactive_key))
        free = max(0, limit - usage)
        room = free if room is None else min(room, free)
    return room


def _mem_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def available_memory() -> int:
    """Bytes this process may still use: ``MemAvailable`` (``/proc/meminfo``), capped by the room
    left under a cgroup v2 or v1 memory limit; where neither can be read, the free physical pages
    (``os.sysconf``), else :data:`FALLBACK_AVAILABLE`."""
    available = _mem_available()
    if available is None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, ValueError, OSError):
            available = None
    if available is None or available <= 0:
        available = FALLBACK_AVAILABLE
    room = _cgroup_room()
    return available if room is None else min(available, room)
