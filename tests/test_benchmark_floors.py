"""benchmarks/fit.py's work counting: the MLP FLOPs of a known tiny network, forward and backward
(the counts behind the compute floors; no timings)."""
import importlib.util
from pathlib import Path

import torch
from torch import nn

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "fit.py"
spec = importlib.util.spec_from_file_location("fit_benchmark", SCRIPT)
fit_benchmark = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fit_benchmark)

# 3 -> 4 -> 2: Σ in·out = 12 + 8 = 20, so 2 · 20 = 40 FLOPs per point forward
TINY = 40


def tiny_mlp(frozen: bool) -> nn.Module:
    net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    for p in net.parameters():
        p.requires_grad_(not frozen)
    return net


def test_mlp_flops_of_a_known_network():
    assert fit_benchmark.mlp_flops(tiny_mlp(True), 5) == 5 * TINY == 200
    assert fit_benchmark.mlp_flops(nn.Linear(15, 128), 1) == 2 * 15 * 128


def counted(frozen: bool, x_grad: bool, backward: bool, shape=(5, 3)) -> dict:
    c = fit_benchmark.WorkCounter().install(patch_product=False)
    try:
        net = tiny_mlp(frozen)
        x = torch.randn(*shape, requires_grad=x_grad)
        with c.context("sdf_s"):
            y = net(x)
        if backward:
            with c.context("backward_s"):
                y.sum().backward()
    finally:
        c.uninstall()
    return c.counts


def test_forward_flops_counted_per_row_and_thread_count():
    t = torch.get_num_threads()
    assert counted(True, False, False) == {"sdf_s": {f"flops@{t}": 200}}
    assert counted(True, False, False, shape=(2, 7, 3)) == {"sdf_s": {f"flops@{t}": 14 * TINY}}


def test_backward_flops_input_gradients_only_with_frozen_weights():
    t = torch.get_num_threads()
    # the fit's case: weights frozen, gradients flow to the input: 1× the forward per layer
    assert counted(True, True, True) == {"sdf_s": {f"flops@{t}": 200}, "backward_s": {f"flops@{t}": 200}}
    # nothing requires grad: no backward work (and no graph)
    assert counted(True, False, False) == {"sdf_s": {f"flops@{t}": 200}}


def test_backward_flops_with_weight_gradients():
    t = torch.get_num_threads()
    # first layer: weight gradient only (its input needs none) = 1×; second: input + weight = 2×
    assert counted(False, False, True) == {"sdf_s": {f"flops@{t}": 200},
                                           "backward_s": {f"flops@{t}": 5 * 2 * 12 + 2 * 5 * 2 * 8}}


def test_uninstall_stops_counting_and_unnested_work_goes_to_other():
    c = fit_benchmark.WorkCounter().install(patch_product=False)
    tiny_mlp(True)(torch.randn(1, 3))
    c.uninstall()
    tiny_mlp(True)(torch.randn(1, 3))
    assert c.counts == {"other": {f"flops@{torch.get_num_threads()}": TINY}}
