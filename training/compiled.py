"""A training function (a loss, the value pass) under torch.compile that falls back to eager torch
where compiling fails."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch


class Compiled:
    """``fn`` compiled (when ``compile``), called like ``fn``. If compiled code cannot run here (no
    C++ compiler, ...), it warns once and runs ``fn`` eagerly from then on."""

    def __init__(self, fn: Callable, compile: bool):
        self.eager = self.fn = fn
        if compile:
            import torch._dynamo as dynamo

            # one graph per padded minibatch width (a multiple of 4) over a whole run
            dynamo.config.cache_size_limit = max(dynamo.config.cache_size_limit, 64)
            self.fn = torch.compile(fn, dynamic=False)

    def __call__(self, *args):
        try:
            return self.fn(*args)
        except Exception as e:
            if self.fn is self.eager:
                raise
            warnings.warn(f"torch.compile failed ({type(e).__name__}: {str(e)[:200]}); continuing without it",
                          stacklevel=2)
            self.fn = self.eager
            return self.fn(*args)
