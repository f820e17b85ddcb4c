"""numba kernels announced: the first compilation of a module's kernels in a process logs one notice.

numba compiles only where its cache has no entry (``cache=True``: ``__pycache__`` beside the module, or
``NUMBA_CACHE_DIR``) for the kernel, its argument types and this CPU: a warm cache loads in milliseconds
and says nothing. ``make install`` fills the cache (:func:`tlprob.inference.compile_ahead`).
"""

from __future__ import annotations

import logging

from numba.core import event as numba_event


class _CompileNotice(numba_event.Listener):
    """Logs ``message`` (warning level, so that it shows by default) once per process, when numba starts
    compiling a function defined in one of ``modules``."""

    def __init__(self, modules: tuple[str, ...], message: str, log: logging.Logger) -> None:
        self.modules, self.message, self.log, self.said = modules, message, log, False

    def on_start(self, event) -> None:
        function = getattr(event.data.get("dispatcher"), "py_func", None)
        if not self.said and getattr(function, "__module__", None) in self.modules:
            self.said = True
            self.log.warning(self.message)

    def on_end(self, event) -> None:
        pass


def announce_compilation(modules: tuple[str, ...], message: str, log: logging.Logger) -> None:
    """Log ``message`` on ``log`` the first time in this process that numba compiles a kernel of ``modules``."""
    numba_event.register("numba:compile", _CompileNotice(modules, message, log))
