r"""Batched weight gradients for the layers of a Python loop: the fast form of ``rssm.RSSM.observe``.

A layer used at each of T steps of a recurrence, y_t = x_t W, has the weight gradient

    ∂L/∂W = Σ_t x_tᵀ g_t = Xᵀ G,   g_t = ∂L/∂y_t,

which autograd forms term by term: T matmuls over the N rows of one step (16 in the RSSM's
posterior loop), each writing a full-size gradient that is then added to the running sum. At
small N that traffic costs more than the arithmetic. ``loop_weight_grads`` records (x_t, g_t)
during the backward pass instead and forms Xᵀ G in one matmul over all T·N rows. The values
and gradients are those of plain autograd (up to the order of float sums); only the speed
changes. Inside the block each ``nn.Linear`` and ``networks.BlockLinear`` of the given modules
routes its matmul through its tape (an instance ``forward``, as the fast forms are put in
place, fast/__init__.py; the layer's own, plain or fast, is back on exit).

    with loop_weight_grads(layer_a, layer_b):
        for t in range(T):
            h = step(h, x[t])          # uses layer_a and layer_b
    loss(h).backward()                 # each weight's gradient: one matmul

``observe`` is ``RSSM.observe`` run inside that block over the layers of the filtering step.
"""

from __future__ import annotations

import contextlib
import functools

import torch
import torch.nn as nn
import torch.nn.functional as F

from networks import BlockLinear
from rssm import RSSM

_plain_observe = RSSM.observe  # the definition (rssm.py)


class _LoopWeight(torch.autograd.Function):
    """Identity on the weight; its backward hands autograd the tape's summed gradient."""

    @staticmethod
    def forward(ctx, weight, tape):
        ctx.tape = tape
        ctx.set_materialize_grads(False)
        return weight.view_as(weight)

    @staticmethod
    def backward(ctx, _):  # the steps send nothing here: they recorded (x_t, g_t) instead
        return ctx.tape.weight_grad(), None


class _TapedMatmul(torch.autograd.Function):
    """y = x Wᵀ + b (dense W: O × I) or y_g = x_g W_g (blocks W: G × I × O, no bias). Its
    backward returns ∂L/∂x and ∂L/∂b and, instead of ∂L/∂W, records (x, ∂L/∂y) on the tape."""

    @staticmethod
    def forward(ctx, x, weight, bias, tape):
        ctx.save_for_backward(x, weight)
        ctx.tape = tape
        if weight.dim() == 3:
            return torch.bmm(x, weight)
        if tape.weight_t is None:
            return F.linear(x, weight, bias)
        rows = x.reshape(-1, x.shape[-1])  # x Wᵀ from the tape's contiguous Wᵀ (fast/linear.py: the NN GEMM)
        y = rows @ tape.weight_t if bias is None else torch.addmm(bias, rows, tape.weight_t)
        return y.view(*x.shape[:-1], weight.shape[0])

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        if ctx.needs_input_grad[1]:
            ctx.tape.record(x, grad)
        grad_x = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_x = grad @ weight if weight.dim() == 2 else torch.bmm(grad, weight.transpose(1, 2))
        if ctx.needs_input_grad[2]:
            grad_bias = grad.reshape(-1, grad.shape[-1]).sum(0)
        return grad_x, None, grad_bias, None


class WeightTape:
    r"""A layer's weight gradient over all steps of a loop, as one matmul.

        ∂L/∂W = Σ_t x_tᵀ g_t = Xᵀ G,   X = [x_1; …; x_T] (T·N, I),  G = [g_1; …; g_T] (T·N, O)

    The tape records (x_t, g_t) as each step's backward runs and computes Xᵀ G once at the
    end. The order is autograd's own: the weight enters the loop through one ``_LoopWeight``
    node that every step's matmul reads, and autograd runs a node's backward only after all of
    its consumers'. The sum is the same; only the rounding differs (one matmul instead of T
    partial sums).

    Shapes: weight (O, I) for a dense layer, x (..., I) → (..., O); or (G, I, O) for G blocks,
    x (G, N, I) → (G, N, O). The weight is given in the compute dtype.
    """

    def __init__(self, weight: torch.Tensor):
        self.inputs, self.grads = [], []
        self.weight = _LoopWeight.apply(weight, self)
        # A dense weight on the CPU is also kept as a contiguous Wᵀ for the forward products:
        # MKL's NN GEMM beats F.linear's NT form several times over at the loop's 16 rows.
        self.weight_t = None
        if weight.dim() == 2 and weight.device.type == "cpu" and not torch.compiler.is_compiling():
            self.weight_t = weight.detach().t().contiguous()

    def matmul(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """x Wᵀ + b (dense; b optional) or x_g W_g (blocks)."""
        dtype = self.weight.dtype
        bias = None if bias is None else bias.to(dtype)
        return _TapedMatmul.apply(x.to(dtype), self.weight, bias, self)

    def record(self, x: torch.Tensor, grad: torch.Tensor):
        self.inputs.append(x)
        self.grads.append(grad)

    def weight_grad(self) -> torch.Tensor | None:
        if not self.inputs:
            return None
        inputs, grads = self.inputs, self.grads
        self.inputs, self.grads = [], []
        if self.weight.dim() == 2:  # Gᵀ X: (O, T·N) @ (T·N, I)
            x = torch.cat([x.reshape(-1, x.shape[-1]) for x in inputs])
            grad = torch.cat([g.reshape(-1, g.shape[-1]) for g in grads])
            return grad.t() @ x
        x, grad = torch.cat(inputs, 1), torch.cat(grads, 1)  # (G, T·N, I), (G, T·N, O)
        return torch.bmm(x.transpose(1, 2), grad)  # (G, I, O)


def _taped_forward(layer: nn.Module, tape: WeightTape):
    """The layer's forward with its matmul on the tape (the same function as its own forward)."""
    if isinstance(layer, BlockLinear):
        def forward(x):
            lead = x.shape[:-1]
            y = tape.matmul(x.reshape(-1, layer.blocks, layer.weight.shape[1]).transpose(0, 1))  # (G, N, O/G)
            return y.transpose(0, 1).reshape(*lead, -1) + layer.bias.to(y.dtype)
    else:
        def forward(x):
            return tape.matmul(x, layer.bias)
    return forward


@contextlib.contextmanager
def loop_weight_grads(*modules: nn.Module, enabled: bool = True):
    r"""Inside the block, every ``nn.Linear`` and ``BlockLinear`` in ``modules`` sums its weight
    gradient over all of its calls in one matmul (``WeightTape``): wrap a Python loop that
    applies the same layers at each step. Same values and gradients (up to rounding); outside
    the block the layers are ordinary. Does nothing without grad mode or with ``enabled=False``.

    Under autocast each weight is cast once, on entry, to the autocast dtype.
    """
    layers = [m for module in modules for m in module.modules() if isinstance(m, (nn.Linear, BlockLinear))]
    if not (enabled and torch.is_grad_enabled() and layers):
        yield
        return
    device = layers[0].weight.device.type
    dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else None
    own = [vars(layer).get("forward") for layer in layers]  # a fast form in place, or None
    for layer in layers:
        layer.forward = _taped_forward(layer, WeightTape(layer.weight.to(dtype or layer.weight.dtype)))
    try:
        yield
    finally:
        for layer, forward in zip(layers, own):
            if forward is None:
                del layer.forward  # back to the class's forward
            else:
                layer.forward = forward


def loop_layers(rssm: RSSM) -> list[nn.Module]:
    """The layers that the filtering step applies at every time step (all but the prior)."""
    return [rssm.in_deter, rssm.in_stoch, rssm.in_action, rssm.gru_in, rssm.gru_out, rssm.posterior_net]


def compiled(rssm: RSSM) -> bool:
    r"""Whether torch.compile runs part of the filtering loop: ``rssm.observe`` being traced,
    a step method replaced on the instance by another than a fast form (``rssm.core =
    torch.compile(rssm.core)``, as ``infra.compile.compile_agent`` does) or a module compiled in place (``module.compile()``). The
    tape is Python state written during the backward pass, which dynamo cannot trace, so the
    loop then runs plain."""
    replaced = (vars(rssm).get(name) for name in ("obs_step", "core", "posterior_logits"))
    return (torch.compiler.is_compiling()
            or any(step is not None and not isinstance(step, functools.partial) for step in replaced)
            or any(getattr(m, "_compiled_call_impl", None) is not None for m in rssm.modules()))


def observe(self: RSSM, stoch, deter, prev_action, embed, is_first):
    r"""``RSSM.observe``, fast form: the same loop with the weight gradient of every layer of the
    filtering step summed over the T steps in one matmul (skipped under torch.compile)."""
    with loop_weight_grads(*loop_layers(self), enabled=not compiled(self)):
        return _plain_observe(self, stoch, deter, prev_action, embed, is_first)
