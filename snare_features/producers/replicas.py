"""Data parallelism inside one process: replicas of a model, each on its share of a batch, in threads on a CPU.

Why: the demo encoder's image tower (a ResNet of width 12-16 at 96 px) runs convolutions too short for torch's
intra-op threads, which gained 1.2x from the second core of a 2-core machine, where two replicas of one thread
each, on half of the batch each, gained 1.16-1.26x on the warm-up step (``benchmarks/warmup_replicas.py``).

The math does not depend on how the shares run: each replica's BatchNorm normalises its own share (ghost
batches), the loss is computed on all shares' outputs together, each replica back-propagates its share, the
gradients are summed into the first replica (the one the optimizer steps), and after each step the others copy
its weights and every replica takes the mean of their running statistics. On a CPU the shares run in threads
(torch releases the GIL in its kernels, and autograd runs a CPU backward in the thread that calls it); on a GPU
one after the other.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import torch

Encode = Callable[..., Sequence[torch.Tensor]]  # (replica, *its share's inputs) -> outputs


class Replicas:
    """``n`` copies of ``model`` (the first is ``model`` itself) stepped as one; with ``threads`` (a CPU) each in
    its own thread with its share of torch's threads. A context manager: it restores torch's thread count."""

    def __init__(self, model: torch.nn.Module, n: int, threads: bool) -> None:
        if n < 1:
            raise ValueError(f"replicas must be at least 1 (got {n})")
        self.models = [model, *(copy.deepcopy(model) for _ in range(n - 1))]
        self.n = n
        # listed once: walking the modules for them twice a step cost 3-9 ms of a 100-150 ms warm-up step
        self._parameters = [list(m.parameters()) for m in self.models]
        self._statistics = [[b for b in m.buffers() if b.is_floating_point()] for m in self.models]
        self._torch_threads = torch.get_num_threads()
        self._pool = ThreadPoolExecutor(max_workers=n) if threads and n > 1 and self._torch_threads > 1 else None
        self._outputs: list[Sequence[torch.Tensor]] = []
        self._leaves: list[list[torch.Tensor]] = []

    def __enter__(self) -> Replicas:
        if self._pool is not None:  # the replicas' threads share the cores torch had
            torch.set_num_threads(max(1, self._torch_threads // self.n))
        return self

    def __exit__(self, *_: object) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            torch.set_num_threads(self._torch_threads)

    def _each(self, fn: Callable[[int], object]) -> list:
        return list(self._pool.map(fn, range(self.n))) if self._pool is not None else [fn(k) for k in range(self.n)]

    def forward(self, encode: Encode, shares: Sequence[Sequence[torch.Tensor]]) -> list[list[torch.Tensor]]:
        """``encode(replica k, *shares[k])`` for every share k; returns their outputs as leaves that require
        grad, for a loss over all shares (``backward`` carries its gradient back into the replicas)."""
        if len(shares) != self.n:
            raise ValueError(f"{len(shares)} shares for {self.n} replicas")
        self._outputs = self._each(lambda k: encode(self.models[k], *shares[k]))
        self._leaves = [[t.detach().requires_grad_() for t in out] for out in self._outputs]
        return self._leaves

    def backward(self, loss: torch.Tensor) -> None:
        """Back-propagate ``loss`` (built on ``forward``'s leaves) through every replica; the gradients end up
        summed in the first replica's parameters, the others' are cleared."""
        loss.backward()

        def share(k: int) -> None:
            pairs = [(t, leaf.grad) for t, leaf in zip(self._outputs[k], self._leaves[k], strict=True)
                     if leaf.grad is not None]
            if pairs:
                torch.autograd.backward([t for t, _ in pairs], [g for _, g in pairs])

        self._each(share)
        self._outputs, self._leaves = [], []
        first = self._parameters[0]
        for other in self._parameters[1:]:
            pairs = [(p, q) for p, q in zip(first, other, strict=True) if q.grad is not None]
            summed = [(p, q) for p, q in pairs if p.grad is not None]
            if summed:  # one call for all of them, the same sums
                torch._foreach_add_([p.grad for p, _ in summed], [q.grad for _, q in summed])
            for p, q in pairs:
                if p.grad is None:
                    p.grad = q.grad
                q.grad = None

    @torch.no_grad()
    def sync(self) -> None:
        """After the optimizer's step: every replica takes the first one's weights and the mean running
        statistics (BatchNorm's mean and variance; integer buffers such as its batch count are equal already)."""
        if self.n == 1:
            return
        for others in self._parameters[1:]:
            torch._foreach_copy_(others, self._parameters[0])
        for buffers in zip(*self._statistics, strict=True):
            mean = torch.stack(buffers).mean(0)
            for b in buffers:
                b.copy_(mean)
