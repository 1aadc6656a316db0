"""MLP heads of the fields: torch by default, tinycudann's fused MLP where asked for and importable."""

from __future__ import annotations

import warnings
from typing import List, Literal

from torch import Tensor, nn

from ilov3splat_ns.kernels import hash_grid
from ilov3splat_ns.kernels.hash_grid import HashGridConfigError, tcnn_available


class _TcnnMLP(nn.Module):
    """tinycudann MLP whose output is cast back to float32 (tcnn computes in float16 on most GPUs)."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-1]
        out = self.network(x.reshape(-1, x.shape[-1]))
        return out.float().reshape(*lead, out.shape[-1])


def make_mlp(
    in_dim: int,
    hidden_dim: int,
    num_hidden_layers: int,
    out_dim: int,
    implementation: Literal["auto", "tcnn", "torch"] = "torch",
) -> nn.Module:
    """An MLP head: ``num_hidden_layers`` hidden ReLU layers of width ``hidden_dim``, then a linear output.

    ``implementation="torch"`` builds ``nn.Sequential`` of ``nn.Linear``/``nn.ReLU``. ``"auto"``/``"tcnn"``
    build tinycudann's FullyFusedMLP (widths 16-128) or CutlassMLP (other widths) when tinycudann imports and
    CUDA is present (``"tcnn"`` warns when it falls back to torch). The two have different parameter layouts
    (tcnn: one flat, padded ``params``), so their state_dicts do not interchange.

    Args:
        in_dim: input width.
        hidden_dim: width of each hidden layer.
        num_hidden_layers: number of hidden layers (0: a single linear layer).
        out_dim: output width.
        implementation: "auto", "tcnn" or "torch".

    Returns:
        A module mapping [..., in_dim] to [..., out_dim] (float32).
    """
    if min(in_dim, hidden_dim, out_dim) < 1 or num_hidden_layers < 0:
        raise HashGridConfigError(
            f"make_mlp needs positive widths and num_hidden_layers >= 0, got in_dim={in_dim}, "
            f"hidden_dim={hidden_dim}, num_hidden_layers={num_hidden_layers}, out_dim={out_dim}."
        )
    if implementation not in ("auto", "tcnn", "torch"):
        raise HashGridConfigError(f"make_mlp implementation must be auto, tcnn or torch, got {implementation!r}.")
    if implementation in ("auto", "tcnn") and num_hidden_layers >= 1:
        if tcnn_available():
            network_config = {
                "otype": "FullyFusedMLP" if hidden_dim in (16, 32, 64, 128) else "CutlassMLP",
                "activation": "ReLU",
                "output_activation": "None",
                "n_neurons": hidden_dim,
                "n_hidden_layers": num_hidden_layers,
            }
            return _TcnnMLP(hash_grid._import_tcnn().Network(in_dim, out_dim, network_config))
        if implementation == "tcnn":
            warnings.warn(
                f"make_mlp(implementation='tcnn') but tinycudann is unusable "
                f"({hash_grid._TCNN_IMPORT_ERROR or 'torch sees no CUDA device'}); building a torch MLP.",
                stacklevel=2,
            )
    layers: List[nn.Module] = []
    width = in_dim
    for _ in range(num_hidden_layers):
        layers += [nn.Linear(width, hidden_dim), nn.ReLU(inplace=True)]
        width = hidden_dim
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)
