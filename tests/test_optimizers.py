"""The fused-Adam optimiser config: when it is on, that its updates equal torch's default Adam, and that gsplat's
densification (which rewrites parameters and Adam moments) works with it."""

from __future__ import annotations

import pytest
import torch
from gsplat.strategy import ops

from ilov3splat_ns.ilov3splat_config import FusedAdamOptimizerConfig, gaussian_optimizers


def _params(seed: int, device: str = "cpu") -> dict:
    gen = torch.Generator().manual_seed(seed)
    shapes = {"means": (50, 3), "instance_features": (50, 8)}
    return {k: torch.nn.Parameter(torch.randn(*s, generator=gen).to(device)) for k, s in shapes.items()}


def _steps(params: dict, optimizers: dict, num_steps: int, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    for _ in range(num_steps):
        for name, param in params.items():
            param.grad = torch.randn(param.shape, generator=gen).to(param.device)
            optimizers[name].step()


def test_fused_by_default_on_one_device():
    cpu = FusedAdamOptimizerConfig(lr=0.01, eps=1e-15).setup([torch.nn.Parameter(torch.zeros(3))])
    assert cpu.defaults["fused"] is True
    assert FusedAdamOptimizerConfig(fused=False).setup([torch.nn.Parameter(torch.zeros(3))]).defaults["fused"] is False
    group = {"params": [torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))]}
    assert FusedAdamOptimizerConfig().setup([group]).defaults["fused"] is True
    # every group of the method uses it
    assert all(isinstance(group["optimizer"], FusedAdamOptimizerConfig) for group in gaussian_optimizers().values())


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=[pytest.mark.gpu, pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA")])])  # fmt: skip
def test_fused_adam_equals_the_default_adam_through_a_densification(device):
    """Same Adam steps before and after gsplat duplicates and removes Gaussians (moments copied / dropped)."""
    fused = FusedAdamOptimizerConfig(lr=0.01, eps=1e-15)
    results = []
    for config in (fused, FusedAdamOptimizerConfig(lr=0.01, eps=1e-15, fused=False)):
        params = _params(0, device)
        optimizers = {name: config.setup([p]) for name, p in params.items()}
        assert optimizers["means"].defaults["fused"] is (config.fused is None)
        _steps(params, optimizers, 3, seed=1)
        grow = torch.zeros(50, dtype=torch.bool, device=device)
        grow[::4] = True
        ops.duplicate(params, optimizers, {}, grow)  # 13 Gaussians copied with their moments
        drop = torch.zeros(63, dtype=torch.bool, device=device)
        drop[::5] = True
        ops.remove(params, optimizers, {}, drop)
        _steps(params, optimizers, 3, seed=2)
        results.append({k: v.detach().cpu() for k, v in params.items()})
    for name in results[0]:
        assert results[0][name].shape == (50, results[0][name].shape[1])
        torch.testing.assert_close(results[0][name], results[1][name], rtol=1e-6, atol=1e-6)
