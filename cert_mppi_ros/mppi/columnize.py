r"""A graph rewrite that turns small dense layers of a traced rollout step into per-column arithmetic.

Inductor calls an external GEMM for every ``nn.Linear`` of the residual network (a few microseconds of
call overhead each for a (B, 16) x (16, 16) product) and writes every activation to memory between the
calls. For the small layers of an MPPI motion model it is faster to expand ``y_j = b_j + sum_i W_ji x_i``
into scalar-weighted sums of the (B,) columns ``x_i``: the whole step then becomes element-wise work that
Inductor fuses into a few vectorized loops over the rollouts, with the activations in registers.

:func:`columnize` rewrites an ATen graph from ``make_fx`` (weights as constants). A value of shape
(B, *S) with a small trailing shape S is tracked as its columns (the (B,) tensors of each index of S);
stacks, concatenations, dense layers with constant weights, element-wise operations, views over S,
sums over S, selects and unbinds act on the columns; anything else receives the value re-stacked. The
result computes the same function (sums re-associated: equal to rounding).
"""

from __future__ import annotations

import itertools
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import fx

aten = torch.ops.aten

# element-wise operations applied column by column (further arguments must be Python scalars)
_UNARY = {
    aten.tanh.default,
    aten.sin.default,
    aten.cos.default,
    aten.tan.default,
    aten.exp.default,
    aten.abs.default,
    aten.neg.default,
    aten.sigmoid.default,
    aten.relu.default,
    aten.clamp.default,
    aten.clamp_min.default,
    aten.clamp_max.default,
    aten.detach.default,
    aten.alias.default,
    aten.clone.default,
    aten.pow.Tensor_Scalar,
}
_BINARY = {
    aten.add.Tensor,
    aten.sub.Tensor,
    aten.mul.Tensor,
    aten.div.Tensor,
    aten.maximum.default,
    aten.minimum.default,
}
_TRANSPOSES = {aten.t.default, aten.permute.default, aten.transpose.int}


@dataclass
class Columns:
    """A (B, *shape) tensor held as its columns ``items`` (row-major over ``shape``), each a (B,) node;
    ``rows`` marks the transposed (shape[0], B) tensor of a 1-D shape; ``batch`` is B."""

    items: list[fx.Node]
    shape: tuple[int, ...]
    batch: int
    rows: bool = False

    def at(self, index: tuple[int, ...]) -> fx.Node:
        flat = 0
        for i, size in zip(index, self.shape, strict=True):
            flat = flat * size + (0 if size == 1 else i)
        return self.items[flat]


# views and copies of a constant that are still a constant (applied to its value by _constant_value)
_CONSTANT_VIEWS = {
    *_TRANSPOSES,
    aten.select.int,
    aten.slice.Tensor,
    aten.lift_fresh_copy.default,
    aten.detach.default,
    aten.alias.default,
    aten.clone.default,
}


def _constant_value(gm: fx.GraphModule, node: Any) -> torch.Tensor | None:
    """The value of a constant node (a get_attr, possibly through views and copies such as a transpose or a
    select of it), or None."""
    ops = []
    while isinstance(node, fx.Node) and node.op == "call_function" and node.target in _CONSTANT_VIEWS:
        if node.kwargs or any(isinstance(a, fx.Node) for a in node.args[1:]):
            return None
        ops.append(node)
        node = node.args[0]
    if not (isinstance(node, fx.Node) and node.op == "get_attr"):
        return None
    value = getattr(gm, str(node.target))
    if not isinstance(value, torch.Tensor):
        return None
    for op in reversed(ops):
        value = op.target(value, *op.args[1:])
    return value.detach()


def _lookup(env: dict[fx.Node, Any], arg: Any) -> Any:
    """``arg`` with every old node replaced by its value in ``env`` (lists and tuples too)."""
    if isinstance(arg, fx.Node):
        return env[arg]
    if isinstance(arg, list | tuple):
        return type(arg)(_lookup(env, a) for a in arg)
    return arg


def _shape(node: Any) -> tuple[int, ...] | None:
    value = node.meta.get("val") if isinstance(node, fx.Node) else None
    return tuple(int(s) for s in value.shape) if isinstance(value, torch.Tensor) else None


# A narrow layer (at most max_features outputs) may read up to this many times max_features inputs when its
# input already is columns: a bilinear Koopman model's regressors [z, q, q (x) z] (60 of them) mapped to the
# 4 states. Its input is never picked out of a plain (B, F) tensor (strided reads: a 64-wide GEMM output
# stays a GEMM operand).
WIDE_INPUT_FACTOR = 8


def _expandable(
    gm: fx.GraphModule, node: fx.Node, max_features: int, max_weights: int, wide: bool = False
) -> int:
    """Entries of the constant weight of a small dense layer ``node`` (addmm/mm), or 0; ``wide`` admits
    up to ``WIDE_INPUT_FACTOR * max_features`` inputs for at most ``max_features`` outputs."""
    if node.op != "call_function" or node.target not in (aten.addmm.default, aten.mm.default):
        return 0
    weight = _constant_value(gm, node.args[2] if node.target is aten.addmm.default else node.args[1])
    if weight is None or weight.dim() != 2 or weight.numel() > max_weights:
        return 0
    inputs, outputs = weight.shape
    input_limit = WIDE_INPUT_FACTOR * max_features if wide else max_features
    if outputs > max_features or inputs > input_limit:
        return 0
    return int(weight.numel())


class _Rewrite:
    """The state of one :func:`columnize` pass: the new graph, the old-to-new values and the limits."""

    def __init__(self, gm: fx.GraphModule, max_features: int, max_weights: int) -> None:
        self.gm, self.max_features, self.max_weights = gm, max_features, max_weights
        self.new = fx.Graph()
        self.env: dict[fx.Node, Any] = {}
        self.expanded = 0
        self.wide_budget = 0
        self._stacked: dict[int, fx.Node] = {}

    def call(self, target: Any, *args: Any) -> fx.Node:
        return self.new.call_function(target, tuple(args))

    def plain(self, value: Any) -> Any:
        """A graph value for an ordinary consumer: columns are re-stacked (once per value)."""
        if isinstance(value, Columns):
            if id(value) not in self._stacked:
                if value.rows:
                    self._stacked[id(value)] = self.call(aten.stack.default, value.items, 0)
                else:
                    node = self.call(aten.stack.default, value.items, -1)
                    if len(value.shape) > 1:
                        node = self.call(aten.view.default, node, [value.batch, *value.shape])
                    self._stacked[id(value)] = node
            return self._stacked[id(value)]
        if isinstance(value, list):
            return [self.plain(v) for v in value]
        if isinstance(value, tuple):
            return tuple(self.plain(v) for v in value)
        return value

    def as_columns(self, original: Any, value: Any, batch: int | None = None) -> Columns | None:
        """Columns of a value: itself, or the selects of a small (B, F) node (B = ``batch`` if given)."""
        if isinstance(value, Columns):
            return None if value.rows or (batch is not None and value.batch != batch) else value
        shape = _shape(original)
        if (
            isinstance(value, fx.Node)
            and shape is not None
            and len(shape) == 2
            and shape[1] <= self.max_features
            and (batch is None or shape[0] == batch)
        ):
            return Columns(
                [self.call(aten.select.int, value, 1, i) for i in range(shape[1])], (shape[1],), shape[0]
            )
        return None

    def broadcast(self, a: Columns, b: Columns, fn: Any) -> Columns | None:
        if len(a.shape) != len(b.shape):
            return None
        shape = []
        for x, y in zip(a.shape, b.shape, strict=True):
            if x != y and 1 not in (x, y):
                return None
            shape.append(max(x, y))
        items = [fn(a.at(i), b.at(i)) for i in itertools.product(*(range(s) for s in shape))]
        return Columns(items, tuple(shape), a.batch)


# One handler per ATen target: (rewrite, node, its args, their new values) -> the node's new value (Columns,
# a list of columns, a column) or None to copy the node with its inputs re-stacked.
Handler = Callable[[_Rewrite, fx.Node, tuple[Any, ...], list[Any]], Any]


def _stack(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    if len(args) < 2 or args[1] not in (-1, 1):
        return None
    parts = values[0]
    shapes = [_shape(a) for a in args[0]]
    batches = {s[0] for s in shapes if s is not None and len(s) == 1}
    if (
        all(isinstance(p, fx.Node) for p in parts)
        and all(s is not None and len(s) == 1 for s in shapes)
        and len(batches) == 1
        and len(parts) <= rw.max_features
    ):
        return Columns(list(parts), (len(parts),), batches.pop())
    # Columns of one shape stacked along a trailing dimension (a dictionary's [cos, sin] of (B, 1) angle
    # picks): still columns, in row-major order over the new shape. Left to the copy, the stack is a
    # row-major (B, ...) buffer whose strided reads keep Inductor from vectorizing the whole step.
    if not parts or not all(isinstance(p, Columns) and not p.rows for p in parts):
        return None
    first = parts[0]
    if any(p.shape != first.shape or p.batch != first.batch for p in parts):
        return None
    rank = len(first.shape) + 1  # of each part, batch included
    dim = args[1] + rank + 1 if args[1] < 0 else args[1]
    if not 1 <= dim <= rank or len(parts) * len(first.items) > rw.max_features:
        return None
    k = dim - 1  # position of the new dimension in the non-batch shape
    shape = (*first.shape[:k], len(parts), *first.shape[k:])
    items = [
        parts[index[k]].at((*index[:k], *index[k + 1 :]))
        for index in itertools.product(*(range(s) for s in shape))
    ]
    return Columns(items, shape, first.batch)


def _cat(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    if not (len(args) < 2 or args[1] in (-1, 1)):
        return None
    maybe = [rw.as_columns(a, v) for a, v in zip(args[0], values[0], strict=True)]
    # all() below checks every piece is not None before it is used; mypy cannot narrow through all()
    pieces = cast(list[Columns], maybe)
    if all(p is not None and len(p.shape) == 1 for p in pieces) and len({p.batch for p in pieces}) == 1:
        return Columns(
            [i for p in pieces for i in p.items], (sum(p.shape[0] for p in pieces),), pieces[0].batch
        )
    return None


def _dense(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    """``addmm`` / ``mm`` with a constant small weight: ``y_j = b_j + sum_i W_ij x_i`` per column."""
    bias_node, x_node, w_node = (
        (args[0], args[1], args[2]) if node.target is aten.addmm.default else (None, *args[:2])
    )
    weight = _constant_value(rw.gm, w_node)
    bias = None if bias_node is None else _constant_value(rw.gm, bias_node)
    small = _expandable(rw.gm, node, rw.max_features, rw.max_weights)
    wide = 0
    if not small and isinstance(rw.env[x_node], Columns):
        wide = _expandable(rw.gm, node, rw.max_features, rw.max_weights, wide=True)
        wide = wide if wide <= rw.wide_budget else 0
    if not (
        weight is not None
        and (small or wide)
        and (bias_node is None or (bias is not None and bias.numel() == weight.shape[1]))
        and len(node.args) <= 3
        and not node.kwargs
    ):
        return None
    x = rw.as_columns(x_node, rw.env[x_node])
    if x is None or x.shape != (weight.shape[0],):
        return None
    items = []
    for j in range(weight.shape[1]):
        acc = None
        for i, column in enumerate(x.items):
            w = float(weight[i, j])
            if w == 0.0:
                continue
            term = rw.call(aten.mul.Tensor, column, w)
            acc = term if acc is None else rw.call(aten.add.Tensor, acc, term)
        b = 0.0 if bias is None else float(bias.reshape(-1)[j])
        if acc is None:
            acc = rw.call(aten.mul.Tensor, x.items[0], 0.0)
        items.append(rw.call(aten.add.Tensor, acc, b) if b != 0.0 else acc)
    rw.expanded += 1
    rw.wide_budget -= wide
    return Columns(items, (weight.shape[1],), x.batch)


def _unary(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    if not isinstance(values[0], Columns) or node.kwargs:
        return None
    extra = values[1:]
    if any(isinstance(e, fx.Node | Columns | list) for e in extra):
        return None
    c = values[0]
    return Columns([rw.call(node.target, item, *extra) for item in c.items], c.shape, c.batch, c.rows)


def _binary(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    if len(args) != 2 or node.kwargs:
        return None
    target = node.target
    x, y = values
    if not (isinstance(x, Columns) or isinstance(y, Columns)):
        return None
    if not isinstance(y, fx.Node | Columns):  # Python scalar
        return Columns([rw.call(target, i, y) for i in x.items], x.shape, x.batch, x.rows)
    if not isinstance(x, fx.Node | Columns):
        return Columns([rw.call(target, x, i) for i in y.items], y.shape, y.batch, y.rows)
    constant = _constant_value(rw.gm, args[1] if isinstance(x, Columns) else args[0])
    cols = x if isinstance(x, Columns) else y
    while constant is not None and constant.dim() > len(cols.shape) and constant.shape[0] == 1:
        constant = constant[0]
    if constant is None:
        a, b = rw.as_columns(args[0], x, cols.batch), rw.as_columns(args[1], y, cols.batch)
        if a is None or b is None:
            return None
        return rw.broadcast(a, b, lambda p, q: rw.call(target, p, q))
    if cols.rows or constant.numel() > rw.max_features or constant.dim() > len(cols.shape):
        return None
    try:
        full = torch.broadcast_to(constant, cols.shape)
    except RuntimeError:
        return None
    index = list(itertools.product(*(range(s) for s in cols.shape)))
    if isinstance(x, Columns):
        items = [rw.call(target, cols.at(i), float(full[i])) for i in index]
    else:
        items = [rw.call(target, float(full[i]), cols.at(i)) for i in index]
    return Columns(items, cols.shape, cols.batch)


def _columns_in_order(values: list[Any]) -> Columns | None:
    """The first value if it is column-major Columns (not the transposed rows form), else None."""
    c = values[0]
    return c if isinstance(c, Columns) and not c.rows else None


def _view(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    c = _columns_in_order(values)
    if c is None:
        return None
    size = list(args[1])
    if size[0] in (c.batch, -1) and math.prod(size[1:]) == len(c.items) and all(s > 0 for s in size[1:]):
        return Columns(c.items, tuple(int(s) for s in size[1:]), c.batch)
    return None


def _unsqueeze(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    """A new size-1 dimension anywhere after the batch (of columns, or of a small (B, F) value's selects:
    the ``q[:, :, None] * z[:, None, :]`` of a bilinear Koopman model's coupling features)."""
    c = rw.as_columns(args[0], values[0]) if not isinstance(values[0], Columns) else values[0]
    if c is None or c.rows:
        return None
    rank = len(c.shape) + 1  # with the batch
    dim = args[1] + rank + 1 if args[1] < 0 else args[1]
    if not 1 <= dim <= rank:
        return None
    return Columns(c.items, (*c.shape[: dim - 1], 1, *c.shape[dim - 1 :]), c.batch)


def _clamp_tensor(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    """``clamp(x, low, high)`` with constant tensor bounds (a model's input box), column by column."""
    if len(args) != 3 or node.kwargs:
        return None
    x = values[0] if isinstance(values[0], Columns) else rw.as_columns(args[0], values[0])
    low, high = (_constant_value(rw.gm, a) for a in args[1:])
    if x is None or x.rows or low is None or high is None:
        return None
    try:
        low, high = (torch.broadcast_to(b, x.shape) for b in (low, high))
    except RuntimeError:
        return None
    index = list(itertools.product(*(range(s) for s in x.shape)))
    items = [rw.call(aten.clamp.default, x.at(i), float(low[i]), float(high[i])) for i in index]
    return Columns(items, x.shape, x.batch)


def _sum(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    c = _columns_in_order(values)
    if c is None:
        return None
    dims = [d % (len(c.shape) + 1) for d in args[1]]
    if not (len(dims) == 1 and dims[0] >= 1 and len(node.args) == 2 and not node.kwargs):
        return None
    axis = dims[0] - 1
    rest = [s for k, s in enumerate(c.shape) if k != axis]
    items = []
    for index in itertools.product(*(range(s) for s in rest)):
        acc = None
        for a in range(c.shape[axis]):
            full = (*index[:axis], a, *index[axis:])
            acc = c.at(full) if acc is None else rw.call(aten.add.Tensor, acc, c.at(full))
        items.append(acc)
    return Columns(items, tuple(rest), c.batch) if rest else items[0]


def _unbind(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    c = values[0]
    if not isinstance(c, Columns):
        return None
    if len(c.shape) == 1 and (args[1] if len(args) > 1 else 0) in ((0,) if c.rows else (-1, 1)):
        return list(c.items)
    return None


def _getitem(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    return values[0][args[1]] if isinstance(values[0], list) else None


def _select(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    c = values[0]
    if isinstance(c, Columns) and len(c.shape) == 1 and args[1] in ((0,) if c.rows else (-1, 1)):
        return c.items[args[2]]
    return None


def _permute(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    c = values[0]
    if isinstance(c, Columns) and len(c.shape) == 1 and list(args[1]) == [1, 0]:
        return Columns(c.items, c.shape, c.batch, not c.rows)
    return None


def _index_select(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    """``index_select(x, 1, idx)`` with a constant index: the columns it picks (a dictionary's monomials)."""
    if len(args) != 3 or args[1] not in (-1, 1) or node.kwargs:
        return None
    index = _constant_value(rw.gm, args[2])
    x = rw.as_columns(args[0], values[0])
    if index is None or index.dim() != 1 or x is None or len(x.shape) != 1 or index.numel() > rw.max_features:
        return None
    picks = [int(i) for i in index.tolist()]
    if any(not -x.shape[0] <= i < x.shape[0] for i in picks):
        return None
    return Columns([x.items[i] for i in picks], (len(picks),), x.batch)


def _slice(rw: _Rewrite, node: fx.Node, args: tuple[Any, ...], values: list[Any]) -> Any:
    """``x[:, start:end:step]`` of columns (dim 1, step >= 1)."""
    c = _columns_in_order(values)
    if c is None or len(c.shape) != 1 or node.kwargs:
        return None
    dim, start, end, step = (list(args[1:]) + [0, None, None, 1][len(args) - 1 :])[:4]
    if dim not in (-1, 1) or not isinstance(step, int) or step < 1:
        return None
    items = c.items[slice(start, end, step)]
    return Columns(items, (len(items),), c.batch) if items else None


HANDLERS: dict[Any, Handler] = {
    aten.clamp.Tensor: _clamp_tensor,
    aten.stack.default: _stack,
    aten.cat.default: _cat,
    aten.addmm.default: _dense,
    aten.mm.default: _dense,
    **dict.fromkeys(_UNARY, _unary),
    **dict.fromkeys(_BINARY, _binary),
    aten.view.default: _view,
    aten.unsqueeze.default: _unsqueeze,
    aten.sum.dim_IntList: _sum,
    aten.unbind.int: _unbind,
    operator.getitem: _getitem,
    aten.select.int: _select,
    aten.permute.default: _permute,
    aten.index_select.default: _index_select,
    aten.slice.Tensor: _slice,
}


def columnize(
    gm: fx.GraphModule, max_features: int = 32, max_weights: int = 1024, max_total: int = 4096
) -> int:
    """Rewrite ``gm`` in place (see the module docstring); returns the number of dense layers expanded.

    Only layers whose constant weight has at most ``max_features`` inputs and outputs and at most
    ``max_weights`` entries are expanded, only tensors of at most ``max_features`` trailing elements are
    held as columns, and a graph whose expandable weights exceed ``max_total`` entries in all (e.g. a
    latent model integrated with RK4: several copies of its networks per step) is left unchanged. Wider
    networks stay GEMMs: measured on the 2 x 64 vanilla NODE (RK4), expanding its 5 -> 64 and 64 -> 4
    layers around the 64 x 64 GEMM doubled the rollout time (79.5 vs 39.8 ms per control step) and
    compiled 3x longer. A narrow layer (at most ``max_features`` outputs) whose input is already held as
    columns may read up to ``WIDE_INPUT_FACTOR * max_features`` of them (a bilinear Koopman model's 60
    regressors), within what ``max_total`` leaves. Each ATen target is rewritten by its entry of
    :data:`HANDLERS`.
    """
    total = sum(_expandable(gm, node, max_features, max_weights) for node in gm.graph.nodes)
    if total > max_total:
        return 0
    rw = _Rewrite(gm, max_features, max_weights)
    rw.wide_budget = max_total - total  # wide layers only expand within what the small ones left
    new, env = rw.new, rw.env
    for node in gm.graph.nodes:
        if node.op == "placeholder":
            env[node] = new.placeholder(node.name)
            env[node].meta = dict(node.meta)
            continue
        if node.op == "get_attr":
            env[node] = new.get_attr(str(node.target))
            continue
        if node.op == "output":
            new.output(rw.plain(fx.node.map_arg(node.args[0], lambda n: env[n])))
            continue
        handler = HANDLERS.get(node.target)
        values = [_lookup(env, a) for a in node.args]
        result = None if handler is None else handler(rw, node, node.args, values)
        if result is None:
            result = new.node_copy(node, lambda n: rw.plain(env[n]))
        env[node] = result
    new.eliminate_dead_code()
    new.lint()
    gm.graph = new
    gm.recompile()
    return rw.expanded
