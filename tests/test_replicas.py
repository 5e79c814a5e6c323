"""Replicas (producers/replicas.py): a batch stepped in shares on copies of a model, in threads on a CPU, is the same
step as one model on the whole batch where the model has no batch statistics, and BatchNorm's running statistics
end up the replicas' mean."""

from __future__ import annotations

import copy
from collections.abc import Iterator

import pytest
import torch

from snare_features.producers.replicas import Replicas


def mlp() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.GELU(), torch.nn.Linear(16, 3))


def layer(model: torch.nn.Module, x: torch.Tensor) -> tuple[torch.Tensor]:
    return (model(x),)


def loss_over(outputs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """A loss that couples the shares (a softmax over the whole batch's first channel), as a contrastive one does."""
    return torch.nn.functional.cross_entropy(outputs, targets) + torch.log_softmax(outputs[:, 0], 0).mean()


@pytest.fixture
def two_torch_threads() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("threads", [False, True])
def test_two_replicas_on_two_shares_take_the_step_one_model_takes_on_the_whole_batch(threads: bool,
                                                                                     two_torch_threads: None) -> None:
    x, y = torch.randn(10, 6), torch.randint(0, 3, (10,))
    alone, shared = mlp(), mlp()
    optimizers = [torch.optim.SGD(m.parameters(), lr=0.1) for m in (alone, shared)]
    with Replicas(shared, 2, threads=threads) as replicas:
        for _ in range(3):
            loss_over(alone(x), y).backward()
            optimizers[0].step()
            optimizers[0].zero_grad()
            leaves = replicas.forward(layer, [(x[:4],), (x[4:],)])
            replicas.backward(loss_over(torch.cat([out for out, in leaves]), y))
            assert all(p.grad is None for p in replicas.models[1].parameters())  # summed into the first, cleared
            optimizers[1].step()
            optimizers[1].zero_grad()
            replicas.sync()
        for p, q, r in zip(alone.parameters(), shared.parameters(), replicas.models[1].parameters(), strict=True):
            assert torch.allclose(p, q, atol=1e-6) and torch.equal(q, r)
    assert torch.get_num_threads() == 2  # restored after the replicas' threads of one torch thread each


def test_each_share_is_normalised_by_its_own_batch_statistics_and_the_running_ones_are_the_replicas_mean(
        two_torch_threads: None) -> None:
    torch.manual_seed(0)
    norm = torch.nn.BatchNorm1d(4)
    reference = copy.deepcopy(norm)
    first, second = torch.randn(8, 4) * 3 + 1, torch.randn(8, 4) - 2
    with Replicas(norm, 2, threads=True) as replicas:
        leaves = replicas.forward(layer, [(first,), (second,)])
        assert torch.allclose(leaves[0][0], copy.deepcopy(reference)(first), atol=1e-6)  # ghost batches
        replicas.backward(sum(out.pow(2).sum() for out, in leaves))
        replicas.sync()
    a, b = copy.deepcopy(reference), copy.deepcopy(reference)
    a(first), b(second)
    for name in ("running_mean", "running_var"):
        mean = (getattr(a, name) + getattr(b, name)) / 2
        assert all(torch.allclose(getattr(m, name), mean) for m in replicas.models), name


def test_a_replica_count_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        Replicas(mlp(), 0, threads=False)
