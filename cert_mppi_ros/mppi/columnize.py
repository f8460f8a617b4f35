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
from dataclasses import dataclass
from typing import Any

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


def _constant_value(gm: fx.GraphModule, node: Any) -> torch.Tensor | None:
    """The value of a constant node (a get_attr, possibly transposed), or None."""
    ops = []
    while isinstance(node, fx.Node) and node.op == "call_function" and node.target in _TRANSPOSES:
        ops.append(node)
        node = node.args[0]
    if not (isinstance(node, fx.Node) and node.op == "get_attr"):
        return None
    value = getattr(gm, str(node.target))
    if not isinstance(value, torch.Tensor):
        return None
    for op in reversed(ops):
        if op.target is aten.t.default:
            value = value.t()
        elif op.target is aten.permute.default:
            value = value.permute(*op.args[1])
        else:
            value = value.transpose(op.args[1], op.args[2])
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


def _expandable(gm: fx.GraphModule, node: fx.Node, max_features: int, max_weights: int) -> int:
    """Entries of the constant weight of a small dense layer ``node`` (addmm/mm), or 0."""
    if node.op != "call_function" or node.target not in (aten.addmm.default, aten.mm.default):
        return 0
    weight = _constant_value(gm, node.args[2] if node.target is aten.addmm.default else node.args[1])
    if (
        weight is None
        or weight.dim() != 2
        or max(weight.shape) > max_features
        or weight.numel() > max_weights
    ):
        return 0
    return int(weight.numel())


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
    compiled 3x longer.
    """
    total = sum(_expandable(gm, node, max_features, max_weights) for node in gm.graph.nodes)
    if total > max_total:
        return 0
    old = gm.graph
    new = fx.Graph()
    env: dict[fx.Node, Any] = {}
    expanded = 0

    def call(target: Any, *args: Any) -> fx.Node:
        return new.call_function(target, tuple(args))

    stacked: dict[int, fx.Node] = {}

    def plain(value: Any) -> Any:
        """A graph value for an ordinary consumer: columns are re-stacked (once per value)."""
        if isinstance(value, Columns):
            if id(value) not in stacked:
                if value.rows:
                    stacked[id(value)] = call(aten.stack.default, value.items, 0)
                else:
                    node = call(aten.stack.default, value.items, -1)
                    if len(value.shape) > 1:
                        node = call(aten.view.default, node, [value.batch, *value.shape])
                    stacked[id(value)] = node
            return stacked[id(value)]
        if isinstance(value, list):
            return [plain(v) for v in value]
        if isinstance(value, tuple):
            return tuple(plain(v) for v in value)
        return value

    def as_columns(original: Any, value: Any, batch: int | None = None) -> Columns | None:
        """Columns of a value: itself, or the selects of a small (B, F) node (B = ``batch`` if given)."""
        if isinstance(value, Columns):
            return None if value.rows or (batch is not None and value.batch != batch) else value
        shape = _shape(original)
        if (
            isinstance(value, fx.Node)
            and shape is not None
            and len(shape) == 2
            and shape[1] <= max_features
            and (batch is None or shape[0] == batch)
        ):
            return Columns(
                [call(aten.select.int, value, 1, i) for i in range(shape[1])], (shape[1],), shape[0]
            )
        return None

    def broadcast(a: Columns, b: Columns, fn: Any) -> Columns | None:
        if len(a.shape) != len(b.shape):
            return None
        shape = []
        for x, y in zip(a.shape, b.shape, strict=True):
            if x != y and 1 not in (x, y):
                return None
            shape.append(max(x, y))
        items = [fn(a.at(i), b.at(i)) for i in itertools.product(*(range(s) for s in shape))]
        return Columns(items, tuple(shape), a.batch)

    for node in old.nodes:
        if node.op == "placeholder":
            env[node] = new.placeholder(node.name)
            env[node].meta = dict(node.meta)
            continue
        if node.op == "get_attr":
            env[node] = new.get_attr(str(node.target))
            continue
        if node.op == "output":
            new.output(plain(fx.node.map_arg(node.args[0], lambda n: env[n])))
            continue
        target, args = node.target, node.args
        values = [_lookup(env, a) for a in args]
        result: Any = None

        if target is aten.stack.default and args[1] in (-1, 1):
            parts = values[0]
            shapes = [_shape(a) for a in args[0]]
            batches = {s[0] for s in shapes if s is not None and len(s) == 1}
            if (
                all(isinstance(p, fx.Node) for p in parts)
                and all(s is not None and len(s) == 1 for s in shapes)
                and len(batches) == 1
                and len(parts) <= max_features
            ):
                result = Columns(list(parts), (len(parts),), batches.pop())
        elif target is aten.cat.default and (len(args) < 2 or args[1] in (-1, 1)):
            pieces = [as_columns(a, v) for a, v in zip(args[0], values[0], strict=True)]
            if (
                all(p is not None and len(p.shape) == 1 for p in pieces)
                and len({p.batch for p in pieces}) == 1
            ):
                result = Columns(
                    [i for p in pieces for i in p.items], (sum(p.shape[0] for p in pieces),), pieces[0].batch
                )
        elif target in (aten.addmm.default, aten.mm.default):
            bias_node, x_node, w_node = (
                (args[0], args[1], args[2]) if target is aten.addmm.default else (None, *args[:2])
            )
            weight = _constant_value(gm, w_node)
            bias = None if bias_node is None else _constant_value(gm, bias_node)
            if (
                weight is not None
                and _expandable(gm, node, max_features, max_weights)
                and (bias_node is None or (bias is not None and bias.numel() == weight.shape[1]))
                and len(node.args) <= 3
                and not node.kwargs
            ):
                x = as_columns(x_node, env[x_node])
                if x is not None and x.shape == (weight.shape[0],):
                    items = []
                    for j in range(weight.shape[1]):
                        acc = None
                        for i, column in enumerate(x.items):
                            w = float(weight[i, j])
                            if w == 0.0:
                                continue
                            term = call(aten.mul.Tensor, column, w)
                            acc = term if acc is None else call(aten.add.Tensor, acc, term)
                        b = 0.0 if bias is None else float(bias.reshape(-1)[j])
                        if acc is None:
                            acc = call(aten.mul.Tensor, x.items[0], 0.0)
                        items.append(call(aten.add.Tensor, acc, b) if b != 0.0 else acc)
                    result = Columns(items, (weight.shape[1],), x.batch)
                    expanded += 1
        elif target in _UNARY and isinstance(values[0], Columns) and not node.kwargs:
            extra = values[1:]
            if all(not isinstance(e, fx.Node | Columns | list) for e in extra):
                c = values[0]
                result = Columns([call(target, item, *extra) for item in c.items], c.shape, c.batch, c.rows)
        elif target in _BINARY and len(args) == 2 and not node.kwargs:
            x, y = values
            if isinstance(x, Columns) or isinstance(y, Columns):
                if not isinstance(y, fx.Node | Columns):  # Python scalar
                    result = Columns([call(target, i, y) for i in x.items], x.shape, x.batch, x.rows)
                elif not isinstance(x, fx.Node | Columns):
                    result = Columns([call(target, x, i) for i in y.items], y.shape, y.batch, y.rows)
                else:
                    constant = _constant_value(gm, args[1] if isinstance(x, Columns) else args[0])
                    cols = x if isinstance(x, Columns) else y
                    while (
                        constant is not None and constant.dim() > len(cols.shape) and constant.shape[0] == 1
                    ):
                        constant = constant[0]
                    if (
                        constant is not None
                        and not cols.rows
                        and constant.numel() <= max_features
                        and constant.dim() <= len(cols.shape)
                    ):
                        try:
                            full = torch.broadcast_to(constant, cols.shape)
                        except RuntimeError:
                            full = None
                        if full is not None:
                            index = list(itertools.product(*(range(s) for s in cols.shape)))
                            if isinstance(x, Columns):
                                items = [call(target, cols.at(i), float(full[i])) for i in index]
                            else:
                                items = [call(target, float(full[i]), cols.at(i)) for i in index]
                            result = Columns(items, cols.shape, cols.batch)
                    elif constant is None:
                        batch = (x if isinstance(x, Columns) else y).batch
                        a, b = as_columns(args[0], x, batch), as_columns(args[1], y, batch)
                        if a is not None and b is not None:
                            result = broadcast(a, b, lambda p, q, op=target: call(op, p, q))
        elif target is aten.view.default and isinstance(values[0], Columns) and not values[0].rows:
            c = values[0]
            size = list(args[1])
            if (
                size[0] in (c.batch, -1)
                and math.prod(size[1:]) == len(c.items)
                and all(s > 0 for s in size[1:])
            ):
                result = Columns(c.items, tuple(int(s) for s in size[1:]), c.batch)
        elif target is aten.unsqueeze.default and isinstance(values[0], Columns) and not values[0].rows:
            c = values[0]
            if args[1] in (-1, len(c.shape) + 1):
                result = Columns(c.items, (*c.shape, 1), c.batch)
        elif target is aten.sum.dim_IntList and isinstance(values[0], Columns) and not values[0].rows:
            c = values[0]
            dims = [d % (len(c.shape) + 1) for d in args[1]]
            if len(dims) == 1 and dims[0] >= 1 and len(node.args) == 2 and not node.kwargs:
                axis = dims[0] - 1
                rest = [s for k, s in enumerate(c.shape) if k != axis]
                items = []
                for index in itertools.product(*(range(s) for s in rest)):
                    acc = None
                    for a in range(c.shape[axis]):
                        full = (*index[:axis], a, *index[axis:])
                        acc = c.at(full) if acc is None else call(aten.add.Tensor, acc, c.at(full))
                    items.append(acc)
                result = Columns(items, tuple(rest), c.batch) if rest else items[0]
        elif target is aten.unbind.int and isinstance(values[0], Columns):
            c = values[0]
            if len(c.shape) == 1 and (args[1] if len(args) > 1 else 0) in ((0,) if c.rows else (-1, 1)):
                result = list(c.items)
        elif target is operator.getitem and isinstance(values[0], list):
            result = values[0][args[1]]
        elif target is aten.select.int and isinstance(values[0], Columns) and len(values[0].shape) == 1:
            c = values[0]
            if args[1] in ((0,) if c.rows else (-1, 1)):
                result = c.items[args[2]]
        elif target is aten.permute.default and isinstance(values[0], Columns) and len(values[0].shape) == 1:
            if list(args[1]) == [1, 0]:
                c = values[0]
                result = Columns(c.items, c.shape, c.batch, not c.rows)

        if result is None:
            result = new.node_copy(node, lambda n: plain(env[n]))
        env[node] = result

    new.eliminate_dead_code()
    new.lint()
    gm.graph = new
    gm.recompile()
    return expanded
