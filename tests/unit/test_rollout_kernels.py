"""The fp32 rollout's fused C kernels: the same plans as torch's ops, a check that can fail, a clear fallback."""

import dataclasses

import pytest
import torch

from services.learner import precision as P
from services.learner import rollout_kernels as rk
from services.learner.model import DynamicsModel, PlanNet, RolloutEngine

KERNELS, WHY = rk.load()
needs_kernels = pytest.mark.skipif(KERNELS is None, reason=f"fused kernels not built here: {WHY}")

pytestmark = pytest.mark.usefixtures("one_thread")


def _net_and_inputs(hidden, k, horizon, seed=0):
    if hidden == (200, 200):
        model, states = P.probe_model(hidden, seed=3, n=256, updates=20)
        x0 = torch.as_tensor(states[0], dtype=torch.float32)
    else:
        torch.manual_seed(seed)
        model = DynamicsModel(hidden)
        x0 = torch.randn(9) * 0.1
    u = (torch.randn(k, horizon, 2, generator=torch.Generator().manual_seed(seed + 1)) * 0.5).clamp(-1, 1)
    return PlanNet.base(model).with_setpoint(x0[7:9]), x0, u


@needs_kernels
@pytest.mark.parametrize("hidden", [(200, 200), (16, 24, 8), (12, 12)])
def test_the_fused_rollout_plans_as_the_torch_ops_do(hidden):
    # (200, 200): the real shapes; (16, 24, 8): a middle layer's ReLU and tails; (12, 12): the plain-C paths
    net, x0, u = _net_and_inputs(hidden, 301, 7)
    ref, ref_states = RolloutEngine(fused=False).rollout(net, x0, u, (0, 1, 2, 3))
    split = RolloutEngine(workers=2, chunk_rows=64)
    try:
        for engine in (RolloutEngine(), split):
            assert engine.kernel() == KERNELS.name
            score, states = engine.rollout(net, x0, u, (0, 1, 2, 3))
            spread = float(ref.max() - ref.min())
            assert float((score - ref).abs().max()) <= 1e-5 * spread + 1e-4
            assert int(score.argmax()) == int(ref.argmax())
            torch.testing.assert_close(states, ref_states, rtol=1e-5, atol=1e-5)
            # without states (MPPI skips the last dynamics step): the same scores
            torch.testing.assert_close(engine.rollout(net, x0, u, None)[0], score, rtol=1e-6, atol=1e-3)
    finally:
        split.close()


@needs_kernels
def test_the_check_fails_kernels_that_compute_something_else():
    assert rk.check(KERNELS) is None

    class OffByOne(rk.Kernels):
        def dhead(self, hidden, bh, w, b, s):
            super().dhead(hidden, bh, w, b, s)
            s[-1, 0] += 1.0  # one row's state update wrong

    class NoBias(rk.Kernels):
        def rollout(self, t, layers, *args):
            t = dict(t, **{f"bd{layers - 1}": torch.zeros_like(t[f"bd{layers - 1}"])})
            super().rollout(t, layers, *args)  # the dynamics net's last bias left out

    fields = {f.name: getattr(KERNELS, f.name) for f in dataclasses.fields(KERNELS)}
    for bad in (OffByOne(**fields), NoBias(**fields)):
        why = rk.check(bad)
        assert why is not None and "disagree with numpy" in why


def test_without_a_compiler_the_rollout_keeps_its_torch_ops(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    kernels, why = rk.load.__wrapped__()
    assert kernels is None and "could not run" in why
    monkeypatch.setattr(rk, "load", lambda: (kernels, why))
    engine = RolloutEngine()
    assert engine.kernel() == "torch" and engine.kernel_why == why
    net, x0, u = _net_and_inputs((16, 16), 40, 5)
    score, _ = engine.rollout(net, x0, u)
    torch.testing.assert_close(score, RolloutEngine(fused=False).rollout(net, x0, u)[0])


def test_a_failing_compiler_is_said_with_its_message(monkeypatch, tmp_path):
    cc = tmp_path / "cc"
    cc.write_text("#!/bin/sh\necho 'cc: error: no room on device' >&2\nexit 1\n")
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    kernels, why = rk.load.__wrapped__()
    assert kernels is None and "no room on device" in why
    assert not list(tmp_path.glob("softstewart/kernels/*.so"))  # no half-written library left behind
