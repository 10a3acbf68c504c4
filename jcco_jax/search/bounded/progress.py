"""The bounded search's progress line: the phase running, the certified gap, the nodes."""

from __future__ import annotations

import sys
from typing import Optional

from ...status import pause_all

__all__ = ["Progress"]


class Progress:
    """A tqdm line on stderr (``enabled`` None: on a terminal); every method is a no-op when
    it is off."""

    def __init__(self, enabled: Optional[bool]):
        if enabled is None:
            enabled = sys.stderr.isatty()
        self.bar = None
        if enabled:
            from tqdm import tqdm
            pause_all()                          # a status line (jcco_jax.status) gives the line to the bar
            self.bar = tqdm(total=None, desc="bounded search", file=sys.stderr, leave=False,
                            bar_format="{desc}{postfix} [{elapsed}]")          # tqdm puts ", " before the postfix

    def phase(self, label: str, upper: float, lower: float) -> None:
        """A phase's bound: ``label, gap ...``."""
        if self.bar is not None:
            self.bar.set_postfix_str(f"{label}, gap {(upper - lower) / abs(upper):.2e}")
            self.bar.update(0)

    def search(self, upper: float, lower: float, nodes: int) -> None:
        """The tree search's state: ``gap ..., N nodes``."""
        if self.bar is not None:
            self.bar.set_postfix_str(f"gap {(upper - lower) / abs(upper):.2e}, {nodes:,} nodes")
            self.bar.update(0)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
