"""Large payloads through Zenoh shared memory: one pool per process, a size threshold, no hang.

An 800x600 image costs a hop of TCP loopback through the router (batched into 64 KiB fragments,
copied into the kernel and out again, twice). Zenoh 1.x passes a buffer from a shared-memory pool
as a reference instead when both ends of a link can map it, and falls back to a copy by itself
where they cannot (another host, a peer with shared memory off), so a subscriber always gets the
bytes. A publisher copies a payload at or above ``threshold_bytes`` into a buffer of this
process's pool (zenoh-python offers no way to serialise into it in place: ``ZShmMut`` takes only
slice assignment of bytes); smaller ones keep the copy path, where a pool buffer would cost more
than it saves.

The pool never blocks: an allocation that fails (every buffer still held by slow subscribers)
collects freed chunks, optionally retries for at most ``wait_ms``, and then sends the payload by
copy, counting it as ``exhausted``. Zenoh's own ``BlockOn`` policy would wait without bound,
which is how one stalled subscriber freezes a publisher. The counts go into the node's status
block and from there into the recording's metadata (``SHM_METADATA``).

Receivers need nothing special: ``ZBytes.to_bytes()`` reads a shared buffer like any other, and
the buffer returns to its pool when the sample is dropped, right after that copy. (zenoh-python
1.x exposes no buffer protocol on ``ZBytes``/``ZShm``, so a decode straight from the shared buffer
is not possible from Python; the one copy on receive is the same as on the TCP path.)
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, model_validator

DEFAULT_THRESHOLD_BYTES = 64 * 1024
DEFAULT_POOL_BYTES = 32 * 1024 * 1024
"""Room for ~70 images of 480 KB: three per frame at 30 Hz, held for a few ms each, with room for
a slow consumer and a DROP queue of 16 batches."""
SHM_METADATA = "sonoflow.shm"
"""Recording metadata: the flow's shared-memory settings and each operator's counts."""
_RETRY_SLEEP_S = 0.0005

log = logging.getLogger("sonoflow.shm")

if TYPE_CHECKING:
    import zenoh

Policy = Literal["garbage-collect", "defragment"]


class ShmSettings(BaseModel):
    """The flow's ``shm:`` block: whether large payloads travel as shared memory, and how."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: StrictBool | None = None
    """None (the default): on in wall time, off in sim time (``for_clock``). Zenoh 1.10's shared
    memory can drop a message without a word when its receiver is descheduled for about 100 ms
    before it maps the buffer (eclipse-zenoh/zenoh#2628): a loaded ``--rate 1`` sim sweep lost one
    frame's image and bone mask, its two shared messages, while the frame's small ones arrived
    and no link closed. Wall time counts such a loss like any other; a sim flow must lose nothing,
    so it copies unless its flow says ``enabled: true``."""
    threshold_bytes: StrictInt = Field(DEFAULT_THRESHOLD_BYTES, ge=1)
    """Payloads of at least this many bytes go through the pool; smaller ones are copied."""
    pool_bytes: StrictInt = Field(DEFAULT_POOL_BYTES, ge=64 * 1024)
    """Size of each process's pool (in /dev/shm), allocated on the first large payload."""
    policy: Policy = "garbage-collect"
    """When the pool has no free chunk: ``garbage-collect`` reclaims buffers every subscriber
    has released; ``defragment`` also merges free chunks (slower, for mixed payload sizes)."""
    wait_ms: StrictFloat | StrictInt = Field(0, ge=0, le=1000)
    """How long a put may retry an exhausted pool before it sends by copy (0: not at all)."""

    @model_validator(mode="after")
    def _threshold_fits(self) -> ShmSettings:
        if self.threshold_bytes > self.pool_bytes:
            raise ValueError(f"threshold_bytes ({self.threshold_bytes}) is larger than pool_bytes "
                             f"({self.pool_bytes}): no payload could ever use the pool")
        return self

    def for_clock(self, clock: str) -> ShmSettings:
        """These settings with ``enabled`` decided for a flow on ``clock`` (see ``enabled``)."""
        return self if self.enabled is not None else self.model_copy(update={"enabled": clock == "wall"})


def default_shm_settings() -> ShmSettings:
    return ShmSettings.model_validate({})


def session_config(settings: ShmSettings | None) -> dict[str, str]:
    """Zenoh config entries (path -> JSON5) for a session of a flow with these settings.

    Off: shared memory off, so every link copies (a pure TCP flow). On: Zenoh's own transport
    optimisation (which would copy payloads above 3 KiB into an internal pool on its own) is
    bounded by the same threshold, so small payloads really keep the copy path.
    """
    if settings is None:
        return {}
    if not settings.enabled:
        return {"transport/shared_memory/enabled": "false"}
    return {
        "transport/shared_memory/enabled": "true",
        "transport/shared_memory/transport_optimization/message_size_threshold": json.dumps(settings.threshold_bytes),
    }


def alloc_policy(name: Policy) -> Any:
    """The zenoh allocation policy for ``name``: never ``BlockOn``, so an allocation never waits."""
    import zenoh.shm as zshm  # here, not at the top: the flow schema imports this module

    if name == "defragment":
        return zshm.GarbageCollect(zshm.Defragment())
    return zshm.GarbageCollect()


@dataclass
class ShmStats:
    """What one process's pool did, for the status block (all counts of payloads)."""

    shared: int = 0
    """Sent from a pool buffer."""
    exhausted: int = 0
    """At or above the threshold but sent by copy: no free buffer in time."""
    unavailable: int = 0
    """At or above the threshold but sent by copy: the pool could not be created (e.g. no /dev/shm)."""

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ShmPool:
    """One process's shared-memory pool, created on the first payload that needs it."""

    def __init__(self, settings: ShmSettings, *,
                 provider_factory: Callable[[int], Any] | None = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.settings = settings
        self.stats = ShmStats()
        self.error: str | None = None
        """Why the pool could not be created, if it could not."""
        import zenoh.shm as zshm

        self._factory = provider_factory or zshm.ShmProvider.default_backend
        self._sleep = sleep
        self._provider: Any = None
        self._policy = alloc_policy(settings.policy)

    def wants(self, size: int) -> bool:
        return bool(self.settings.enabled) and size >= self.settings.threshold_bytes

    def _open(self) -> Any:
        import zenoh

        if self._provider is None and self.error is None:
            try:
                provider = self._factory(self.settings.pool_bytes)
            except (zenoh.ZError, OSError, RuntimeError) as exc:
                self.error = f"{type(exc).__name__}: {exc}"
                log.warning("no shared-memory pool of %d bytes (%s): large payloads go by copy",
                            self.settings.pool_bytes, self.error)
                return None
            _prefault(provider, self.settings.pool_bytes)
            self._provider = provider
        return self._provider

    def _alloc(self, provider: Any, size: int) -> Any:
        import zenoh

        # Reclaim released chunks first (~1 us), so the allocator hands out the one just freed,
        # still in cache, instead of walking on through the pool: a 480 KB copy into a 32 MiB
        # pool took p50 99 / p99 4175 us without this and 42 / 155 us with it (in-process, 2-core Xeon).
        provider.garbage_collect()
        deadline = time.monotonic() + self.settings.wait_ms / 1000
        while True:
            try:
                return provider.alloc(size, self._policy)
            except zenoh.ZError:
                if time.monotonic() >= deadline:
                    return None
                self._sleep(_RETRY_SLEEP_S)

    def payload(self, data: bytes | bytearray) -> bytes | bytearray | zenoh.ZBytes:
        """``data`` as a pool buffer if it is large enough and one is free; else ``data`` itself."""
        import zenoh

        size = len(data)
        if not self.wants(size):
            return data
        provider = self._open()
        if provider is None:
            self.stats.unavailable += 1
            return data
        buf = self._alloc(provider, size)
        if buf is None:
            self.stats.exhausted += 1
            if self.stats.exhausted == 1:
                log.warning("shared-memory pool of %d bytes exhausted (subscribers still hold its buffers): "
                            "sending by copy, counted in the status block", self.settings.pool_bytes)
            return data
        buf[0:size] = data
        self.stats.shared += 1
        return zenoh.ZBytes(buf)


def _prefault(provider: Any, pool_bytes: int, chunk_bytes: int = 1 << 20) -> None:
    """Fault every page of a fresh pool in now, not on the first frames (the first allocations
    of a fresh pool took milliseconds: a tail a live image stream would see)."""
    import zenoh
    import zenoh.shm as zshm

    chunk_bytes = min(chunk_bytes, pool_bytes // 4)
    zeros = bytes(chunk_bytes)
    held = []
    for _ in range(pool_bytes // chunk_bytes):
        try:
            buf = provider.alloc(chunk_bytes, zshm.JustAlloc())
        except zenoh.ZError:
            break
        buf[0:chunk_bytes] = zeros
        held.append(buf)
    held.clear()
    provider.garbage_collect()


def metadata(settings: ShmSettings, by_operator: dict[str, dict[str, int]]) -> dict[str, str]:
    """The recording's ``SHM_METADATA`` record: settings, and per operator its pool counts."""
    out = {"settings": settings.model_dump_json()}
    out.update({op: json.dumps(counts, sort_keys=True) for op, counts in sorted(by_operator.items())})
    return out
