"""The process's compiled programs, bounded: a process that solves for a day stays up.

Every problem size compiles its own XLA programs (about 26 for a solve), and on the CPU each
holds about 35 memory mappings of its own for as long as it lives; JAX keeps every program it
compiled.  Linux refuses a process more than ``vm.max_map_count`` mappings (65,530 by
default), and past it LLVM's next allocation fails ("Cannot allocate memory") and the
process dies, with memory to spare: a notebook or an experiment loop over varied problems
died after about 55 sizes (docs/performance.md, "A long-lived process").

So each top-level call of the library (:func:`entry`: ``solve``, the searches, the frontier,
the policy, ...) first checks how many programs were compiled since the caches were last
cleared, and the process's mappings; past :data:`PROGRAM_LIMIT` programs or
:data:`MAP_SHARE` of ``vm.max_map_count`` it calls ``jax.clear_caches()`` (and clears the
library's own caches of compiled functions), which releases the programs and their
mappings.  The cost: a size solved before compiles again (as in a new process; with the
persistent compilation cache, a load).  ``jax.clear_caches()`` clears the caller's own
jitted functions too, which then compile again on their next call.

Programs are counted by ``jax.monitoring`` listeners registered on the first call (never at
import): every program compiled or read from the persistent compilation cache (JAX's
``/jax/core/compile/backend_compile_duration``), those read from the cache
(``/jax/compilation_cache/cache_hits``) and the seconds spent compiling.  :func:`stats`
reports the counts; :func:`set_program_limit` changes the limit (None: never clear);
:class:`CompileWatch` measures the compilation inside a stretch of work (the time-limited
solve separates a program's compilation from its run this way).

On the CPU the top-level calls also run one at a time in a process: a call made while
another thread's runs waits for it (:func:`entry`).  XLA's CPU runtime (jaxlib 0.10.2)
can hang for good when two threads run at once programs with LAPACK calls (eigh, solve; the
perspective bound's program is one): a race, not every time (``bench/threads_hang.py``
counts it), but two threads each running ``bounded_search`` with a 40 s limit on single
controller n = 60 had not answered after 170 s, every thread waiting, 0 % CPU
(docs/performance.md, "Several threads").
"""

from __future__ import annotations

import contextlib
import functools
import gc
import threading
from typing import Callable, List, NamedTuple, Optional

__all__ = ["PROGRAM_LIMIT", "MAP_SHARE", "ProgramStats", "CompileWatch", "entry", "keep_room", "stats",
           "set_program_limit", "register_cache", "memory_maps", "max_map_count", "COMPILE_EVENTS", "older_emitters_jit",
           "OLDER_EMITTERS"]

#: programs compiled since the last clear past which the caches are cleared (about 21,000
#: mappings on the CPU: a third of Linux's default limit)
PROGRAM_LIMIT = 600
#: share of ``vm.max_map_count`` past which the caches are cleared whatever the count
MAP_SHARE = 0.5
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_SAVED_EVENT = "/jax/compilation_cache/compile_time_saved_sec"
#: the stages of making a program (tracing, lowering, XLA's compilation or the persistent
#: cache's read): their time spans are what :class:`CompileWatch` adds up
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  _COMPILE_EVENT)


class ProgramStats(NamedTuple):
    """compiled: programs compiled by this process since the first library call; live: since
    the last clear (an upper bound on those alive); clears: times the caches were cleared;
    maps: the process's memory mappings now (-1 where /proc is not readable); max_maps:
    vm.max_map_count (-1 where unknown); limit: the program limit in force (None: none);
    cache_hits: of the programs compiled, those read from the persistent compilation cache;
    compile_seconds: the seconds XLA spent on them (reads from the cache included)."""

    compiled: int
    live: int
    clears: int
    maps: int
    max_maps: int
    limit: Optional[int]
    cache_hits: int = 0
    compile_seconds: float = 0.0


class _State:
    def __init__(self):
        self.lock = threading.RLock()      # the compile listener may fire inside a clear
        self.listening = False
        self.compiled = 0
        self.cache_hits = 0
        self.compile_seconds = 0.0
        self.watches: List["CompileWatch"] = []      # the watches open now (each collects spans)
        self.at_clear = 0
        self.clears = 0
        self.limit: Optional[int] = PROGRAM_LIMIT
        self.caches: List[Callable[[], None]] = []
        self.active = 0                  # library calls running, in every thread
        self.calls = threading.RLock()   # held by the thread whose top-level call runs (CPU)
        self.maps_read_at = -1           # the compile count when the mappings were last read


_STATE = _State()


def _on_event(name: str, seconds: float, **_kw) -> None:
    if name == _COMPILE_EVENT:
        with _STATE.lock:
            _STATE.compiled += 1
            _STATE.compile_seconds += seconds
    elif name == _SAVED_EVENT and _STATE.watches:
        me = threading.get_ident()
        with _STATE.lock:
            for w in _STATE.watches:
                if w.thread == me:
                    w.saved += max(0.0, seconds)


def _on_count(name: str, **_kw) -> None:
    if name == _CACHE_HIT_EVENT:
        with _STATE.lock:
            _STATE.cache_hits += 1


def _on_span(name: str, start: float, end: float, **_kw) -> None:
    if _STATE.watches and name in COMPILE_EVENTS:
        me = threading.get_ident()          # JAX records a span in the thread that made the program
        with _STATE.lock:
            for w in _STATE.watches:
                if w.thread == me:
                    w.spans.append((start, end))


def _listen() -> None:
    if _STATE.listening:
        return
    import jax.monitoring
    with _STATE.lock:
        if not _STATE.listening:
            jax.monitoring.register_event_duration_secs_listener(_on_event)
            jax.monitoring.register_event_listener(_on_count)
            jax.monitoring.register_event_time_span_listener(_on_span)
            _STATE.listening = True


class CompileWatch:
    """``with CompileWatch() as w: ...``: ``w.seconds`` is the wall time the work inside spent
    making programs (tracing, lowering, compiling or reading the persistent cache: the union
    of their time spans, so a program traced inside another counts once); ``w.saved`` the
    compilation seconds the persistent cache saved it (what JAX recorded when it compiled
    the programs it read: what compiling them here would have cost).  Only the programs
    made by the thread that opened it count (another thread's compilation is not this
    work's)."""

    def __init__(self):
        self.spans: List[tuple] = []
        self.saved = 0.0
        self.thread = threading.get_ident()

    def __enter__(self) -> "CompileWatch":
        _listen()
        with _STATE.lock:
            _STATE.watches.append(self)
        return self

    def __exit__(self, *exc) -> None:
        with _STATE.lock:
            _STATE.watches.remove(self)

    @property
    def seconds(self) -> float:
        total, end = 0.0, float("-inf")
        for a, b in sorted(self.spans):
            if b > end:
                total += b - max(a, end)
                end = b
        return total


def memory_maps() -> int:
    """The process's memory mappings (lines of /proc/self/maps), -1 where unreadable."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))
    except OSError:
        return -1


@functools.lru_cache(maxsize=1)
def max_map_count() -> int:
    """vm.max_map_count, -1 where unknown (not Linux)."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return -1


def register_cache(clear: Callable[[], None]) -> None:
    """A cache of the library's own that holds compiled functions (its ``cache_clear``):
    cleared with JAX's."""
    _STATE.caches.append(clear)


def set_program_limit(limit: Optional[int]) -> Optional[int]:
    """Programs compiled since the last clear past which the caches are cleared (None: never;
    then only :data:`MAP_SHARE` of the mapping limit still clears).  Returns the old limit."""
    if limit is not None and (isinstance(limit, bool) or int(limit) != limit or limit < 1):
        raise ValueError(f"limit: expected a positive integer or None, got {limit!r}")
    old, _STATE.limit = _STATE.limit, None if limit is None else int(limit)
    return old


def stats() -> ProgramStats:
    """How many programs this process compiled, how many since the last clear, the clears,
    and the mappings against their limit."""
    _listen()
    return ProgramStats(_STATE.compiled, _STATE.compiled - _STATE.at_clear, _STATE.clears, memory_maps(),
                        max_map_count(), _STATE.limit, cache_hits=_STATE.cache_hits,
                        compile_seconds=_STATE.compile_seconds)


def keep_room() -> bool:
    """Clear JAX's caches (and the library's) where the programs compiled since the last clear
    or the mappings are past their limits, unless a library call is running; returns whether
    it cleared."""
    _listen()
    with _STATE.lock:
        if _STATE.active:
            return False
        return _keep_room_locked()


def _keep_room_locked() -> bool:
    live = _STATE.compiled - _STATE.at_clear
    over = _STATE.limit is not None and live >= _STATE.limit
    if not over and live > 0 and _STATE.maps_read_at != _STATE.compiled:     # read only after new programs
        _STATE.maps_read_at = _STATE.compiled
        top = max_map_count()
        over = top > 0 and memory_maps() >= MAP_SHARE * top
    if not over:
        return False
    import jax
    for clear in _STATE.caches:
        clear()
    jax.clear_caches()
    gc.collect()
    _trim_heap()
    _STATE.at_clear = _STATE.compiled
    _STATE.clears += 1
    return True


def _trim_heap() -> None:
    """Give the freed programs' heap back to the system (glibc's malloc_trim; elsewhere
    nothing): glibc keeps freed heap pages mapped, so without it a clear frees programs but the
    resident memory stays at its high-water mark (measured: docs/performance.md, "A long-lived
    process")."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


#: XLA's options for the programs measured to compile faster and run as fast or faster with
#: XLA's older CPU emitters: those a solve runs once, whose compilation is most of their cost
#: (the policy's two forms, the bounded search's filter: 35-60 % less CPU time compiling,
#: docs/performance.md, "First and warm runs"), and the perspective bound's programs (the
#: kernel, the structured stage values, the latent dual: 40-50 % less compiling and the
#: kernel's batch in 4.3 ms against 7.8 ms, docs/performance.md, "The perspective programs'
#: emitters").  The stage oracle and the decomposition's tables keep XLA's defaults (the
#: tables run slower with the older emitters)
OLDER_EMITTERS = {"xla_cpu_use_fusion_emitters": False}


def older_emitters_jit(fn, **jit_kwargs):
    """``jax.jit(fn)`` compiled with :data:`OLDER_EMITTERS` (CPU options: on the CPU
    backend only); where this XLA does not know them ("No such compile option"), with XLA's
    defaults from then on.  Like a jitted function it has ``lower`` (of the copy in use;
    before the first call on an XLA without these options, its ``compile()`` raises) and
    ``_cache_size`` (the programs of both copies)."""
    import jax
    fast, plain = jax.jit(fn, compiler_options=OLDER_EMITTERS, **jit_kwargs), jax.jit(fn, **jit_kwargs)
    use = [None]

    def chosen():
        if use[0] is None:
            use[0] = fast if jax.default_backend() == "cpu" else plain
        return use[0]

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if chosen() is fast:
            try:
                return fast(*args, **kwargs)
            except Exception as e:              # JAX's runtime error; the message says which
                if "No such compile option" not in str(e):
                    raise
                use[0] = plain
        return plain(*args, **kwargs)

    call.lower = lambda *args, **kwargs: chosen().lower(*args, **kwargs)
    call._cache_size = lambda: fast._cache_size() + plain._cache_size()
    return call


def _one_at_a_time():
    """The lock a top-level call holds while it runs: where its programs may run on the CPU
    (the CPU backend, or a CPU default device set with ``jax.default_device``) the process's
    one (re-entrant: a call inside a call of the same thread passes), else none."""
    import jax
    dev = jax.config.jax_default_device
    cpu = jax.default_backend() == "cpu" or getattr(dev, "platform", dev) == "cpu"
    return _STATE.calls if cpu else contextlib.nullcontext()


def entry(fn):
    """Mark a top-level library call: a call that starts while no other library call runs
    (in any thread) keeps room first (:func:`keep_room`), so a running solve never sees the
    programs it is using cleared.  On the CPU a call waits while another thread's call runs
    (XLA's CPU runtime hangs when two of the library's programs run at once; see the module
    docstring)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _listen()
        with _one_at_a_time():
            with _STATE.lock:
                if _STATE.active == 0:
                    _keep_room_locked()
                _STATE.active += 1
            try:
                return fn(*args, **kwargs)
            finally:
                with _STATE.lock:
                    _STATE.active -= 1

    return wrapper
