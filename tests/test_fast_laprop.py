"""The fast LaProp (fast/laprop.py): the step decided on the device (η and the skip flag as device
tensors), its counters shared per cohort, and its GPU multiply-add, each against the plain
LaProp of optim.py."""

import torch

import fast
from fast.laprop import _add_scaled_
from fast.update import warmup_lr as device_warmup_lr
from optim import LaProp, warmup_lr
from test_optim import grad_sequence, make_params


def test_warmup_lr_of_a_device_count_is_the_same_number():
    for warmup in (1, 7, 1000):
        for k in (0, 1, 5, 6, 7, 999, 1000, 123_456):
            have = device_warmup_lr(torch.tensor(k), 3e-4, warmup)
            assert have.dtype == torch.float64 and have.item() == warmup_lr(k, 3e-4, warmup)


def test_laprop_step_not_finite_leaves_weights_and_state_and_tensor_lr_equals_number():
    """finite False changes nothing (t, L_t, m, v, θ); finite True with η a float64 tensor is the
    step of η the number, to the bit."""
    params, same = make_params(), make_params()
    opt, ref = fast.apply(LaProp(params, lr=1e-2)), LaProp(same, lr=1e-2)
    for t, step_grads in enumerate(grad_sequence(5)):
        bad = t == 2
        for p, q, g in zip(params, same, step_grads):
            p.grad = g.clone()
            q.grad = g.clone()
        if bad:
            params[1].grad[0] = float("inf")
        before = ([p.clone() for p in params], {i: {k: v.clone() if torch.is_tensor(v) else v for k, v in s.items()}
                                                for i, s in opt.state_dict()["state"].items()})
        lr = [1e-2, 3e-2, 2e-2, 5e-3, 1e-2][t]
        opt.step(lr=torch.tensor(lr, dtype=torch.float64), finite=torch.tensor(not bad))
        if bad:
            assert all(torch.equal(a, b) for a, b in zip(params, before[0]))
            state = opt.state_dict()["state"]
            for index, old in before[1].items():
                assert state[index]["step"] == old["step"] and state[index]["lr_sum"] == old["lr_sum"]
                assert torch.equal(state[index]["exp_avg"], old["exp_avg"])
                assert torch.equal(state[index]["exp_avg_sq"], old["exp_avg_sq"])
            continue
        ref.param_groups[0]["lr"] = lr
        ref.step()
        assert all(torch.equal(a, b) for a, b in zip(params, same))
    assert opt.state_dict()["state"][0]["step"] == 4 and type(opt.state_dict()["state"][0]["lr_sum"]) is float


def test_laprop_counters_are_shared_per_cohort_and_split_when_tensors_part():
    params = make_params()
    opt = fast.apply(LaProp(params, lr=1e-2))
    for t, step_grads in enumerate(grad_sequence(3)):
        for p, g in zip(params, step_grads):
            p.grad = None if (p is params[1] and t == 1) else g
        opt.step()
        first, second = opt.state[params[0]], opt.state[params[1]]
        assert (first["step"] is second["step"]) == (t == 0)  # one pair until the bias missed a step
    assert float(opt.state[params[0]]["step"]) == 3 and float(opt.state[params[1]]["step"]) == 2
    loaded = fast.apply(LaProp([torch.nn.Parameter(p.detach().clone()) for p in params], lr=1e-2))
    loaded.load_state_dict(opt.state_dict())
    assert all(torch.is_tensor(s["step"]) and s["lr_sum"].dtype == torch.float64 for s in loaded.state.values())


def test_the_gpu_form_of_the_fast_step_scales_like_the_cpu_form():
    """fast/laprop.py's multiply-add with a 0-dim tensor: per tensor on a CPU (the plain rounding),
    a fused multiply then add on a GPU; the two agree to float32 rounding."""
    gen = torch.Generator().manual_seed(0)
    tensors, others = [torch.randn(7, 3, generator=gen), torch.randn(5, generator=gen)], [torch.randn(7, 3), torch.randn(5)]
    scalar = torch.tensor(-3.7e-4, dtype=torch.float64)
    cpu_form, gpu_form = [t.clone() for t in tensors], [t.clone() for t in tensors]
    _add_scaled_(cpu_form, others, scalar, True)
    _add_scaled_(gpu_form, others, scalar, False)
    for cpu, gpu, t, o in zip(cpu_form, gpu_form, tensors, others):
        torch.testing.assert_close(gpu, cpu, rtol=1e-6, atol=1e-7)
        assert torch.equal(cpu, t.add(o, alpha=float(scalar)))  # the plain form's rounding
