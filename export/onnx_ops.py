"""An ONNX backend for the array-generic maths of ``bpg.runtime.posegraph`` and
``bpg.export.graph_maths``.

``Sym`` values stand for tensors of a graph being built; arithmetic, comparisons, ``@`` and
basic indexing on them append ONNX nodes (opset 18, static shapes). Running the posegraph
functions with :data:`OPS` of a :class:`Builder` therefore writes the same maths that the
numpy reference runs, as a graph, without torch: the one-graph exporter builds the pre- and
post-processing around any network this way (``bpg.export.onegraph``).
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


class Builder:
    """Collects nodes and initialisers of one graph; names are unique per builder."""

    def __init__(self, prefix: str = "pg") -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._ids = itertools.count()
        self.prefix = prefix
        self._consts: dict[tuple, str] = {}
        #: name -> (static shape, dtype) of every value a node of this builder writes
        self.shapes: dict[str, tuple[tuple[int, ...], str]] = {}
        self.ops = _Ops(self)

    def branch(self) -> Builder:
        """A builder for a subgraph (an If branch): its own node list, this builder's names
        and constants (the constants stay initialisers of the main graph)."""
        sub = Builder.__new__(Builder)
        sub.nodes, sub.inits, sub._ids, sub.prefix = [], self.inits, self._ids, self.prefix
        sub._consts, sub.shapes = self._consts, self.shapes
        sub.ops = _Ops(sub)
        return sub

    def name(self, hint: str) -> str:
        return f"{self.prefix}/{hint}_{next(self._ids)}"

    def node(self, op: str, inputs: list[str], shape: tuple[int, ...], dtype: str = "f",
             **attrs: Any) -> Sym:
        out = self.name(op)
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        self.shapes[out] = (tuple(int(d) for d in shape), dtype)
        return Sym(self, out, tuple(int(d) for d in shape), dtype)

    def const(self, value, dtype=np.float32) -> Sym:
        arr = np.asarray(value, dtype=dtype)
        key = (arr.dtype.str, arr.shape, arr.tobytes())
        if key not in self._consts:
            name = self.name("const")
            self.inits.append(numpy_helper.from_array(arr, name))
            self._consts[key] = name
        return Sym(self, self._consts[key], arr.shape, "b" if arr.dtype == bool else "f")

    def ints(self, values) -> str:
        return self.const(np.asarray(values, dtype=np.int64), np.int64).name

    def input(self, name: str, shape: tuple[int, ...]) -> Sym:
        return Sym(self, name, tuple(shape), "f")

    def lift(self, x) -> Sym:
        return x if isinstance(x, Sym) else self.const(x)


class Sym:
    """A float32 (or bool) tensor of static ``shape`` in a :class:`Builder`'s graph."""

    __array_priority__ = 1000  # numpy scalars on the left defer to our operators

    def __init__(self, b: Builder, name: str, shape: tuple[int, ...], dtype: str = "f") -> None:
        self.b, self.name, self.shape, self.dtype = b, name, shape, dtype

    @property
    def ndim(self) -> int:
        return len(self.shape)

    # arithmetic -------------------------------------------------------------------
    def _bin(self, op: str, other, reverse: bool = False, dtype: str = "f") -> Sym:
        o = self.b.lift(other)
        a, c = (o, self) if reverse else (self, o)
        shape = np.broadcast_shapes(a.shape, c.shape)
        return self.b.node(op, [a.name, c.name], shape, dtype)

    def __add__(self, o):
        return self._bin("Add", o)

    def __radd__(self, o):
        return self._bin("Add", o, True)

    def __sub__(self, o):
        return self._bin("Sub", o)

    def __rsub__(self, o):
        return self._bin("Sub", o, True)

    def __mul__(self, o):
        return self._bin("Mul", o)

    def __rmul__(self, o):
        return self._bin("Mul", o, True)

    def __truediv__(self, o):
        return self._bin("Div", o)

    def __rtruediv__(self, o):
        return self._bin("Div", o, True)

    def __neg__(self):
        return self.b.node("Neg", [self.name], self.shape)

    def __ge__(self, o):
        return self._bin("GreaterOrEqual", o, dtype="b")

    def __gt__(self, o):
        return self._bin("Greater", o, dtype="b")

    def __lt__(self, o):
        return self._bin("Less", o, dtype="b")

    def __and__(self, o):
        return self._bin("And", o, dtype="b")

    def __matmul__(self, o):
        o = self.b.lift(o)
        batch = np.broadcast_shapes(self.shape[:-2], o.shape[:-2])
        return self.b.node("MatMul", [self.name, o.name],
                           tuple(batch) + (self.shape[-2], o.shape[-1]))

    # indexing -----------------------------------------------------------------------
    def __getitem__(self, key) -> Sym:
        key = key if isinstance(key, tuple) else (key,)
        if any(k is Ellipsis for k in key):
            i = key.index(Ellipsis)
            n_real = sum(1 for k in key if k is not None and k is not Ellipsis)
            key = key[:i] + (slice(None),) * (self.ndim - n_real) + key[i + 1:]
        starts, ends, axes, squeeze, unsqueeze = [], [], [], [], []
        out_shape: list[int] = []
        axis = 0
        for k in key:
            if k is None:
                unsqueeze.append(len(out_shape))
                out_shape.append(1)
                continue
            n = self.shape[axis]
            if isinstance(k, (int, np.integer)):
                k = int(k) % n
                starts.append(k)
                ends.append(k + 1)
                axes.append(axis)
                squeeze.append(axis)
            elif isinstance(k, slice):
                if k.step not in (None, 1):
                    raise NotImplementedError("strided slices")
                s, e, _ = k.indices(n)
                e = max(e, s)
                if (s, e) != (0, n):
                    starts.append(s)
                    ends.append(e)
                    axes.append(axis)
                out_shape.append(e - s)
            else:
                raise NotImplementedError(f"index {k!r}")
            axis += 1
        out_shape += list(self.shape[axis:])
        x = self
        if axes:
            sliced = list(self.shape)
            for s, e, a in zip(starts, ends, axes, strict=True):
                sliced[a] = e - s
            x = self.b.node("Slice", [x.name, self.b.ints(starts), self.b.ints(ends),
                                      self.b.ints(axes)], tuple(sliced), x.dtype)
        if squeeze:
            shape = [d for a, d in enumerate(x.shape) if a not in squeeze]
            x = self.b.node("Squeeze", [x.name, self.b.ints(squeeze)], tuple(shape), x.dtype)
        if unsqueeze:
            x = self.b.node("Unsqueeze", [x.name, self.b.ints(unsqueeze)], tuple(out_shape),
                            x.dtype)
        assert x.shape == tuple(out_shape), (x.shape, out_shape)
        return x


class _Ops:
    """The ``ops`` namespace of bpg.runtime.posegraph for :class:`Sym` values."""

    def __init__(self, b: Builder) -> None:
        self.b = b

    def cat(self, xs, axis: int) -> Sym:
        xs = [self.b.lift(x) for x in xs]
        if len(xs) == 1:
            return xs[0]
        nd = xs[0].ndim
        ax = axis % nd
        shape = list(xs[0].shape)
        shape[ax] = sum(x.shape[ax] for x in xs)
        return self.b.node("Concat", [x.name for x in xs], tuple(shape), xs[0].dtype, axis=ax)

    def stack(self, xs, axis: int) -> Sym:
        nd = xs[0].ndim + 1
        ax = axis % nd
        ups = []
        for x in xs:
            shape = list(x.shape)
            shape.insert(ax, 1)
            ups.append(self.b.node("Unsqueeze", [x.name, self.b.ints([ax])], tuple(shape)))
        return self.cat(ups, ax)

    def sqrt(self, x: Sym) -> Sym:
        return self.b.node("Sqrt", [x.name], x.shape)

    def abs(self, x: Sym) -> Sym:
        return self.b.node("Abs", [x.name], x.shape)

    def where(self, c: Sym, a, b) -> Sym:
        a, b = self.b.lift(a), self.b.lift(b)
        shape = np.broadcast_shapes(c.shape, a.shape, b.shape)
        return self.b.node("Where", [c.name, a.name, b.name], shape)

    def clamp_min(self, x: Sym, lo: float) -> Sym:
        return self.b.node("Max", [x.name, self.b.const(lo).name], x.shape)

    def maximum(self, x: Sym, y) -> Sym:
        y = self.b.lift(y)
        return self.b.node("Max", [x.name, y.name], np.broadcast_shapes(x.shape, y.shape))

    def minimum(self, x: Sym, y) -> Sym:
        y = self.b.lift(y)
        return self.b.node("Min", [x.name, y.name], np.broadcast_shapes(x.shape, y.shape))

    def sum_last(self, x: Sym) -> Sym:
        return self.b.node("ReduceSum", [x.name, self.b.ints([-1])], x.shape[:-1] + (1,),
                           keepdims=1)

    def t(self, x: Sym) -> Sym:
        perm = list(range(x.ndim))
        perm[-1], perm[-2] = perm[-2], perm[-1]
        return self.b.node("Transpose", [x.name], x.shape[:-2] + (x.shape[-1], x.shape[-2]),
                           perm=perm)

    def const(self, values, like) -> Sym:
        return self.b.const(values)

    def reshape(self, x: Sym, shape) -> Sym:
        shape = tuple(int(d) for d in shape)
        return self.b.node("Reshape", [x.name, self.b.ints(list(shape))], shape, x.dtype)

    def broadcast_to(self, x: Sym, shape) -> Sym:
        shape = tuple(int(d) for d in shape)
        if tuple(x.shape) == shape:
            return x
        return self.b.node("Expand", [x.name, self.b.ints(list(shape))], shape, x.dtype)

    def take(self, x: Sym, idx, axis: int) -> Sym:
        idx = list(idx)
        ax = axis % x.ndim
        shape = list(x.shape)
        shape[ax] = len(idx)
        return self.b.node("Gather", [x.name, self.b.ints(idx)], tuple(shape), axis=ax)

    def split(self, x: Sym, sizes, axis: int) -> list[Sym]:
        ax = axis % x.ndim
        outs = [self.b.name("Split") for _ in sizes]
        self.b.nodes.append(helper.make_node("Split", [x.name, self.b.ints(list(sizes))], outs,
                                             name=outs[0], axis=ax))
        res = []
        for name, n in zip(outs, sizes, strict=True):
            shape = list(x.shape)
            shape[ax] = int(n)
            res.append(Sym(self.b, name, tuple(shape), x.dtype))
            self.b.shapes[name] = (tuple(shape), x.dtype)
        return res

    def sum_sq_last(self, x: Sym) -> Sym:
        return self.b.node("ReduceSumSquare", [x.name, self.b.ints([-1])],
                           x.shape[:-1] + (1,), keepdims=1)

    def any_false(self, mask: Sym) -> Sym:
        """One bool: some entry of ``mask`` is false (the mask's 0/1 minimum below 1/2)."""
        low = self.b.node("ReduceMin", [self.as_float(mask, mask).name], (), keepdims=0)
        return low < 0.5

    def cond(self, pred: Sym, then_fn, else_value: Sym) -> Sym:
        """An If node: ``then_fn(ops)`` built as its then-branch (nodes reading this graph's
        values and constants by name), ``else_value`` passed through by the else-branch."""
        sub = self.b.branch()
        then_out = then_fn(sub.ops)
        if tuple(then_out.shape) != tuple(else_value.shape):
            raise ValueError(f"cond branches differ in shape: {then_out.shape} vs "
                             f"{else_value.shape}")
        else_out = self.b.name("Identity")
        # every value of the branch with its static shape: onnx's shape inference does not
        # see the constant inputs (split sizes, shapes) the branch reads from this graph
        inner = [value_info(o, *self.b.shapes[o]) for n in sub.nodes for o in n.output
                 if o != then_out.name]
        then_graph = helper.make_graph(sub.nodes, self.b.name("then"), [],
                                       [value_info(then_out.name, then_out.shape)],
                                       value_info=inner)
        else_graph = helper.make_graph(
            [helper.make_node("Identity", [else_value.name], [else_out], name=else_out)],
            self.b.name("else"), [], [value_info(else_out, else_value.shape)])
        return self.b.node("If", [pred.name], else_value.shape, then_branch=then_graph,
                           else_branch=else_graph)

    def sign(self, x: Sym) -> Sym:
        return self.b.node("Sign", [x.name], x.shape)

    def as_float(self, mask: Sym, like: Sym) -> Sym:
        """A boolean mask as float 0/1 (a Cast: a Mul with it is cheaper than a Where)."""
        return self.b.node("Cast", [mask.name], mask.shape, to=TensorProto.FLOAT)

    def normalize(self, x: Sym) -> Sym:
        """Unit vectors on the last axis: one LpNormalization (``x / |x|``)."""
        return self.b.node("LpNormalization", [x.name], x.shape, axis=-1, p=2)

    def first_max_mask(self, x: Sym, repeat: int) -> Sym:
        i = self.b.node("ArgMax", [x.name], x.shape[:-1] + (1,), "i", axis=-1, keepdims=1,
                        select_last_index=0)
        k = x.shape[-1]
        blocks = self.b.ints(list(np.repeat(np.arange(k), repeat)))
        return self.b.node("Equal", [i.name, blocks], x.shape[:-1] + (k * repeat,), "b")

    def quat_to_matrix(self, q: Sym) -> Sym:
        from .graph_maths import quat_to_matrix

        return quat_to_matrix(self, q)

    def rotation_pair_features(self, q: Sym) -> Sym:
        from .graph_maths import rotation_pair_features

        return rotation_pair_features(self, q)

    @staticmethod
    def eps(x) -> float:
        return 1e-6  # float32 graphs


_ELEM = {"f": TensorProto.FLOAT, "b": TensorProto.BOOL, "i": TensorProto.INT64}


def value_info(name: str, shape: tuple[int, ...], dtype: str = "f") -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, _ELEM[dtype], list(shape))
