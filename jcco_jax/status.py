"""One line on standard error saying what a long call is doing (docs/cli.md, "What it says
while it works").

A :class:`Status` is on where progress is on (``enabled`` None: standard error is a
terminal; True: always; False: never), and then says what is happening: preparing, which
program is being compiled (the first run of a problem's shape compiles the library's
programs; :data:`PROGRAMS` names them), then what the caller says next.  On a terminal it is
one line rewritten in place (cleared by :meth:`Status.close`); elsewhere one line per message.
Off, every method returns at once.  The compilations are seen through a ``jax.monitoring``
listener, called by JAX as each compilation starts: nothing runs per operation, and nothing
at all while no status is on.  This module imports no JAX (the ``jcco`` command says its
first words before JAX is loaded).
"""

from __future__ import annotations

import sys
import threading
from typing import List, Optional

__all__ = ["Status", "PROGRAMS", "program_text", "pause_all"]

#: the library's programs whose compilation is announced, by function name (others, such as
#: JAX's one-operation programs, pass silently)
PROGRAMS = {
    "policy_matrices": "the policy's dense forms",
    "recursion_arrays": "the policy's recursive form",
    "no_sharing_basis": "the filter and the Riccati recursion",
    "stage_values": "the stage costs of the bounded search",
    "perspective_bounds": "the perspective bound",
    "_stage_value_tables": "the decomposition's stage tables",
    "_centralized_riccati": "the centralized Riccati recursion",
    "shortest_path": "the decomposition's dynamic program",
    "costs_from_tables": "schedule costs from the stage tables",
    "control_cost": "Theorem 4's cost of a schedule",
    "_budget_shortest_path": "the budgeted dynamic program",
    "_budget_shortest_path_segmented": "the budgeted dynamic program",
}
_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_LOCK = threading.Lock()
_LISTENING: List[bool] = []
#: the statuses that announce compilations now (the listener reads this list)
_OPEN: List["Status"] = []


def program_text(fun_name: str) -> Optional[str]:
    """The words for a program JAX names ``jit(f)`` (None: not announced)."""
    name = fun_name[4:-1] if fun_name.startswith("jit(") and fun_name.endswith(")") else fun_name
    return PROGRAMS.get(name)


def _on_start(event: str, _value: float, fun_name: str = "", **_kw) -> None:
    if event != _BACKEND_COMPILE or not _OPEN:
        return
    text = program_text(fun_name)
    if text is not None:
        for st in list(_OPEN):
            st.say(f"compiling {text} (first run of this problem's shape)")


def pause_all() -> None:
    """Pause every status that is on (a progress bar is about to take the line; the caller
    resumes its status with :meth:`Status.watch` afterwards)."""
    for st in list(_OPEN):
        st.pause()


def _listen() -> None:
    with _LOCK:
        if not _LISTENING:
            import jax.monitoring
            jax.monitoring.register_scalar_listener(_on_start)
            _LISTENING.append(True)


class Status:
    """What a call is doing, on standard error, where ``enabled`` (None: on a terminal).

    ``say(text)`` replaces the line; ``watch()`` starts announcing the library's
    compilations (until ``pause()`` or ``close()``); ``close()`` clears the line."""

    def __init__(self, enabled: Optional[bool] = None, stream=None):
        self.stream = sys.stderr if stream is None else stream
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.on = tty if enabled is None else bool(enabled)
        self.tty = tty
        self.shown = False

    def say(self, text: str) -> None:
        if not self.on:
            return
        if self.tty:
            self.stream.write(f"\r\x1b[K{text}")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self.shown = True

    def watch(self) -> "Status":
        """Announce the library's compilations from now on."""
        if self.on:
            _listen()
            with _LOCK:
                if self not in _OPEN:
                    _OPEN.append(self)
        return self

    def pause(self) -> None:
        """Stop announcing compilations and clear the line (a progress bar takes it over)."""
        with _LOCK:
            if self in _OPEN:
                _OPEN.remove(self)
        if self.on and self.tty and self.shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self.shown = False

    def close(self) -> None:
        self.pause()
