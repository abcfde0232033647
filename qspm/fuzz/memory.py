"""Every service's resident memory, and whether it grew while the same messages were sent again."""

from __future__ import annotations

from pathlib import Path

RSS_SAMPLES = 4  # the campaign reads every service's memory at each quarter of its messages
# Growth tolerated while the messages are sent again: the services' high-water marks are
# reached in steps that vary from run to run (tens of MB), so this catches a leak of about
# 0.5 KB a message over 100 000 of them.
LEAK_KIB = 48 * 1024


def rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_all(pids: dict[str, int] | None) -> dict[str, int | None]:
    """Every service's resident memory (KiB), by name."""
    return {service: rss_kib(pid) for service, pid in (pids or {}).items()}


def memory_growing(before: dict[str, int | None], after: dict[str, int | None]) -> list[str]:
    """The services whose memory grew by more than LEAK_KIB while the campaign's messages were
    sent a second time. The first pass raises a service's memory to a high-water mark
    (allocator arenas kept after the largest payloads, Zenoh's buffers); the same messages
    again raise it little if at all, while a leak grows again by as much as it leaked the
    first time."""
    return [
        name
        for name, kib in after.items()
        if kib is not None and before.get(name) is not None and kib - before[name] > LEAK_KIB
    ]
