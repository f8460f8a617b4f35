"""The column rewrite of traced rollout graphs computes the same function with the dense layers expanded."""

from __future__ import annotations

import pytest
import torch
from torch.fx.experimental.proxy_tensor import make_fx

from cert_mppi_ros.mppi.columnize import columnize
from cert_mppi_ros.neural.residual import ResidualDynamics, ResidualNet
from cert_mppi_ros.plants import make_plant

aten = torch.ops.aten


def _count(graph: torch.fx.GraphModule, *targets: object) -> int:
    return sum(1 for node in graph.graph.nodes if node.target in targets)


def _check(fn, *inputs: torch.Tensor, layers: int) -> None:  # type: ignore[no-untyped-def]
    with torch.no_grad():
        expected = fn(*inputs)
        graph = make_fx(fn)(*inputs)
        assert columnize(graph) == layers
        assert _count(graph, aten.addmm.default, aten.mm.default) == 0
        got = graph(*inputs)
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)


def test_residual_step_in_column_layout_is_unchanged() -> None:
    """The MPPI view: (n, B) column buffers, the model on their transposes, the result transposed back."""
    torch.manual_seed(0)
    model = ResidualDynamics(
        make_plant("bicycle"), ResidualNet("bicycle", (16, 16), seed=3, init_scale=0.5).double()
    )

    def step(state: torch.Tensor, control: torch.Tensor, extrinsic: torch.Tensor) -> torch.Tensor:
        derivative = model.derivative(torch.zeros((), dtype=torch.float64), state.T, control.T, extrinsic.T)
        return (state.T + 0.02 * derivative).T.contiguous()

    B = 37
    state = torch.randn(4, B, dtype=torch.float64) + torch.tensor(
        [[0.0], [0.0], [0.0], [8.0]], dtype=torch.float64
    )
    control = 0.3 * torch.randn(2, B, dtype=torch.float64)
    extrinsic = torch.stack([0.3 + 0.6 * torch.rand(B), 6 * torch.rand(B)]).double()
    _check(step, state, control, extrinsic, layers=4)  # coupling, two hidden layers, output


def test_duffing_residual_and_plain_layers() -> None:
    torch.manual_seed(1)
    model = ResidualDynamics(
        make_plant("duffing"), ResidualNet("duffing", (16,), seed=2, init_scale=0.5).double()
    )
    B = 11
    state, control = torch.randn(B, 2, dtype=torch.float64), torch.randn(B, 1, dtype=torch.float64)
    extrinsic = torch.rand(B, 1, dtype=torch.float64)
    _check(
        lambda x, u, w: model.derivative(torch.tensor(0.3, dtype=torch.float64), x, u, w),
        state,
        control,
        extrinsic,
        layers=3,
    )

    layer = torch.nn.Linear(6, 5).double()
    weight = torch.randn(5, 3, dtype=torch.float64)

    def mixed(x: torch.Tensor) -> torch.Tensor:  # a layer on a plain input, a bias-free product, a reduction
        h = torch.relu(layer(x))
        return torch.cat([h @ weight, h.sum(-1, keepdim=True)], -1) * 2.0

    _check(mixed, torch.randn(9, 6, dtype=torch.float64), layers=2)


def test_large_layers_are_left_to_the_gemm() -> None:
    layer = torch.nn.Linear(64, 4).double()
    x = torch.randn(5, 64, dtype=torch.float64)
    with torch.no_grad():
        graph = make_fx(lambda v: torch.tanh(layer(v)))(x)
        assert columnize(graph) == 0
        assert _count(graph, aten.addmm.default) == 1
        torch.testing.assert_close(graph(x), torch.tanh(layer(x)))


def test_a_graph_with_too_many_weights_is_left_unchanged() -> None:
    layers = [torch.nn.Linear(32, 32).double() for _ in range(5)]  # 5 x 1024 entries > 4096
    x = torch.randn(7, 32, dtype=torch.float64)

    def deep(v: torch.Tensor) -> torch.Tensor:
        for layer in layers:
            v = torch.tanh(layer(v))
        return v

    with torch.no_grad():
        graph = make_fx(deep)(x)
        assert columnize(graph) == 0
        assert _count(graph, aten.addmm.default) == 5
        assert columnize(graph, max_total=5 * 1024) == 5
        torch.testing.assert_close(graph(x), deep(x))


def _inner_stacks(graph: torch.fx.GraphModule) -> list[str]:
    """Stacks that feed anything but the graph's output: a value re-stacked into a row-major (B, F) buffer
    inside the step (its strided reads keep Inductor's loops scalar)."""
    return [
        node.name
        for node in graph.graph.nodes
        if node.target is aten.stack.default and any(user.op != "output" for user in node.users)
    ]


@pytest.mark.parametrize("artifact", ["koopman_bicycle.npz", "koopman_bicycle_pose.npz"])
def test_koopman_lifting_picks_its_monomials_as_columns(artifact: str) -> None:
    """A Koopman step (the dictionary's constant-index gathers and slices, its [cos, sin] of the heading,
    then the output map; the pose-frame model's bilinear regressors [z, q, q (x) z] with the clamped
    controls): after the rewrite no index_select, GEMM or inner stack is left, and the step is unchanged."""
    from cert_mppi_ros.core.files import shipped_model
    from cert_mppi_ros.koopman.model import KoopmanModel

    model = KoopmanModel.load(shipped_model(artifact))
    generator = torch.Generator().manual_seed(4)
    B = 23
    state = torch.randn(B, 4, dtype=torch.float64, generator=generator) * torch.tensor([30.0, 5.0, 1.0, 3.0])
    state[:, 3] += 9.0
    control = 0.2 * torch.randn(B, 2, dtype=torch.float64, generator=generator)
    extrinsic = torch.stack(
        [0.3 + 0.6 * torch.rand(B, generator=generator), torch.rand(B, generator=generator)], 1
    )
    step = lambda x, u, xi: model.step(torch.zeros(B, dtype=torch.float64), x, u, xi.double(), model.dt)  # noqa: E731
    with torch.no_grad():
        expected = step(state, control, extrinsic)
        graph = make_fx(step)(state, control, extrinsic)
        assert _count(graph, aten.index_select.default) > 0
        columnize(graph)
        assert _count(graph, aten.index_select.default) == 0
        assert _count(graph, aten.mm.default, aten.addmm.default) == 0
        assert _inner_stacks(graph) == []
        got = graph(state, control, extrinsic)
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)
