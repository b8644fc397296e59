"""The planner's precision: the bf16 rollout, the agreement check (which can fail), the choice."""

import pytest
import torch

from services.learner import precision as P
from services.learner.model import PlanNet, RolloutEngine, bf16_available

needs_bf16 = pytest.mark.skipif(not bf16_available(), reason="no oneDNN bf16 kernels on this torch and CPU")

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def fitted():
    return P.probe_model((200, 200), seed=3, n=256, updates=40)  # the real shapes: small nets agree less


def test_agreement_of_identical_scores_and_of_reversed_ones():
    gen = torch.Generator().manual_seed(0)
    scores = [torch.randn(256, generator=gen) * 1000 for _ in range(8)]
    u0 = [torch.rand(256, 2, generator=gen) * 2 - 1 for _ in range(8)]
    same = P.agreement(scores, [s.clone() for s in scores], u0, 0.1)
    assert same.ok and same.action_err_max == 0 and same.rank_misses == 0
    # a low precision whose ranking is upside down picks other samples: it must fail
    flipped = P.agreement(scores, [-s for s in scores], u0, 0.1)
    assert not flipped.ok and flipped.rank_misses == 8 and flipped.action_misses >= 7
    # a NaN score is a miss, not a crash
    nan = P.agreement(scores[:1], [torch.full((256,), float("nan"))], u0[:1], 0.1)
    assert not nan.ok
    with pytest.raises(ValueError, match="one fp32 and one low-precision"):
        P.agreement(scores, scores[:2], u0, 0.1)


@needs_bf16
def test_bf16_rollout_follows_the_fp32_one(fitted):
    model, states = fitted
    x0 = torch.as_tensor(states[0], dtype=torch.float32)
    u = (torch.randn(300, 12, 2, generator=torch.Generator().manual_seed(1)) * 0.5).clamp(-1, 1)
    base = PlanNet.base(model)
    ref, ref_states = RolloutEngine().rollout(base.with_setpoint(x0[7:9]), x0, u, (0, 1, 2, 3))
    split = RolloutEngine(workers=2, chunk_rows=64)
    try:
        for engine in (RolloutEngine(), split):
            net = base.with_setpoint(x0[7:9], "cpu", "bf16", rows=engine.rows_for(300))
            assert net.precision == "bf16" and net.t["wd0"].dtype == torch.bfloat16
            score, states_ = engine.rollout(net, x0, u, (0, 1, 2, 3))
            assert score.dtype == torch.float32 and states_.dtype == torch.float32
            spread = float(ref.max() - ref.min())
            assert float((score - ref).abs().max()) < 0.03 * spread
            torch.testing.assert_close(states_, ref_states, rtol=0.05, atol=2e-3)
            # without states (MPPI): the same scores
            torch.testing.assert_close(engine.rollout(net, x0, u, None)[0], score)
    finally:
        split.close()


@needs_bf16
def test_the_agreement_check_fails_a_corrupted_low_precision_path(fitted):
    model, states = fitted
    kw = dict(samples=512, horizon=10, temperature=0.1, noise_std=0.5, with_states=False, reps=1)
    engine = RolloutEngine()
    _, _, good = P.compare(engine, model, states[:8], **kw)
    assert good.ok, good

    def corrupted(net: PlanNet) -> PlanNet:
        # a kernel that gets the value head's sign wrong ranks the samples upside down
        return PlanNet({**net.t, "wv_out": -net.t["wv_out"]}, net.n_hidden_layers, net.precision)

    _, _, bad = P.compare(engine, model, states[:8], low_net=corrupted, **kw)
    assert not bad.ok and bad.rank_misses >= 7


def test_fixed_precisions_are_taken_as_asked_and_auto_reports_its_measurement():
    engine = RolloutEngine()
    kw = dict(samples=64, horizon=6, temperature=0.1, noise_std=0.5, with_states=True)
    c = P.choose("fp32", engine, (16, 16), **kw)
    assert (c.precision, c.fp32_ms, c.agreement) == ("fp32", None, None)
    auto = P.choose("auto", engine, (16, 16), **kw)
    assert auto.requested == "auto" and auto.precision in ("fp32", "bf16") and auto.reason
    if bf16_available():
        assert auto.fp32_ms > 0 and auto.bf16_ms > 0 and auto.agreement.probes == P.PROBES
        assert P.choose("bf16", engine, (16, 16), **kw).precision == "bf16"
    assert set(auto.as_dict()) >= {"precision", "requested", "fp32_ms", "bf16_ms", "agreement", "reason"}


def test_bad_precision_is_a_clear_error():
    base = PlanNet.base(P.probe_model((8, 8), n=64, updates=1)[0])
    with pytest.raises(ValueError, match="compute.precision"):
        base.with_setpoint(torch.zeros(2), "cpu", "fp8")


@needs_bf16
def test_a_bf16_agent_plans_learns_and_packs_its_weights_in_the_training_thread(tmp_path):
    import numpy as np

    from services.learner.factory import make_agent
    from shared.config import load_config, replace

    over = {
        "learner.algo": "maxdiff",
        "learner.samples": 64,
        "learner.horizon": 6,
        "learner.batch_size": 16,
        "learner.model_hidden": [32, 32],
        "task.burst_every_steps": 0,
        "compute.precision": "bf16",
    }
    agent = make_agent(replace(load_config("center"), **over))
    assert agent.precision == "bf16" and agent.precision_choice.reason == "asked for"
    obs = np.zeros(9)
    for _ in range(20):
        a = agent.act(obs)
        assert np.all(np.abs(a) <= 1.0)
        nxt = obs.copy()
        nxt[:2] += 0.01 * a
        agent.observe(obs, a, -float((nxt[:2] ** 2).sum()), nxt)
        agent.update()
        obs = nxt
    assert agent.updates_done > 0
    # the update lowered the snapshot (packing is the training thread's work); a plan only folds its setpoint
    assert agent._base.precision == "bf16" and agent._base.rows == agent.engine.rows_for(64)
    assert agent._plan.precision == "bf16"
    agent.save(tmp_path / "a.pt")
    again = make_agent(replace(load_config("center"), **{**over, "compute.precision": "auto"}))
    again.load(tmp_path / "a.pt")
    assert again.precision == "bf16"  # a resumed auto run plans as it started
    np.testing.assert_allclose(again.act(obs), agent.act(obs), atol=1e-6)


def test_training_losses_check_passes_the_same_curve_and_fails_a_drifting_one():
    ref = [10.0 - 0.1 * i for i in range(30)]
    ok, err = P.loss_agreement(ref, list(ref))
    assert ok and err == 0
    drifted = [v * 1.2 for v in ref]  # a low-precision path that trains to a 20 % higher loss
    ok, err = P.loss_agreement(ref, drifted)
    assert not ok and err == pytest.approx(0.2, rel=1e-3)
    assert P.loss_agreement(ref, ref[:-1] + [float("nan")])[0] is False
    with pytest.raises(ValueError, match="same, non-zero length"):
        P.loss_agreement(ref, ref[:3])


def test_update_precision_is_fp32_unless_auto_measures_bf16_paying():
    fixed = P.choose_updates("bf16", (64, 64), torch.device("cpu"), batch_size=32, gamma=0.95)
    assert fixed.precision == "fp32" and fixed.fp32_ms is None  # bf16 *planning* was asked for
    auto = P.choose_updates("auto", (64, 64), torch.device("cpu"), batch_size=32, gamma=0.95)
    assert auto.precision in ("fp32", "bf16") and auto.fp32_ms > 0 and auto.bf16_ms > 0
    assert auto.loss_rel_err is not None and auto.reason
    if auto.precision == "bf16":  # kept only when it pays and keeps fp32's losses
        assert auto.fp32_ms >= P.MIN_SPEEDUP * auto.bf16_ms and auto.loss_rel_err <= P.LOSS_TOL
