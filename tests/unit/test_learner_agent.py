"""The agents behind the Agent interface: acting, learning, bad input, checkpoints."""


import numpy as np
import pytest
import torch

from services.learner.factory import make_agent
from services.runs.reproduce import VARIANT_REACH, VARIANTS
from shared.config import load_config, replace

pytestmark = pytest.mark.usefixtures("one_thread")


def cfg_for(algo, **over):
    base = {
        "learner.algo": algo,
        "learner.samples": 64,
        "learner.horizon": 8,
        "learner.batch_size": 16,
        "learner.updates_per_step": 2,
        "learner.model_hidden": [32, 32],
        "learner.sac_hidden": [32, 32],
        "task.train_steps": 100,
    }
    base.update(over)
    return replace(load_config("center"), **base)


def toy_step(obs, a):
    nxt = obs.copy()
    nxt[2:4] = 0.9 * obs[2:4] + 0.05 * a
    nxt[0:2] = obs[0:2] + 0.1 * nxt[2:4]
    nxt[4:6] = 0.1 * a
    r = -250 * 25 * float(((nxt[:2] - nxt[7:9]) ** 2).sum())
    return nxt, r


def run(agent, obs, steps, learn=True):
    for _ in range(steps):
        a = agent.act(obs, explore=True)
        nxt, r = toy_step(obs, a)
        agent.observe(obs, a, r, nxt)
        if learn:
            agent.update()
        obs = nxt
    return obs


START = np.array([0.05, -0.04, 0, 0, 0, 0, 0, 0, 0], dtype=float)


@pytest.mark.parametrize("algo", ["mppi", "maxdiff", "sac"])
def test_acts_in_bounds_learns_and_checkpoint_round_trips(algo, tmp_path):
    agent = make_agent(cfg_for(algo))
    assert agent.name == algo
    obs = run(agent, START.copy(), 24)
    losses = agent.update()
    assert losses and all(np.isfinite(v) for v in losses.values())
    path = tmp_path / "ckpt.pt"
    agent.save(path)
    fresh = make_agent(cfg_for(algo))
    fresh.load(path)
    np.testing.assert_array_equal(
        fresh.buffer.obs[: len(agent.buffer)], agent.buffer.obs[: len(agent.buffer)]
    )
    assert len(fresh.buffer) == len(agent.buffer)
    for _ in range(3):  # identical actions and identical learning after the reload
        a1, a2 = agent.act(obs), fresh.act(obs)
        np.testing.assert_array_equal(a1, a2)
        assert np.all(np.abs(a1) <= 1.0)
        nxt, r = toy_step(obs, a1)
        agent.observe(obs, a1, r, nxt)
        fresh.observe(obs, a2, r, nxt)
        assert agent.update() == fresh.update()
        obs = nxt
    e1, e2 = agent.act(obs, explore=False), fresh.act(obs, explore=False)
    np.testing.assert_array_equal(e1, e2)
    assert agent.last_plan_ms > 0


def test_same_seed_same_actions_different_seed_differs():
    a = [make_agent(cfg_for("maxdiff")).act(START) for _ in range(2)]
    b = make_agent(cfg_for("maxdiff", **{"learner.seed": 7})).act(START)
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.array_equal(a[0], b)


@pytest.mark.parametrize("algo", ["mppi", "sac"])
def test_nan_observation_is_refused_and_nothing_is_stored(algo):
    agent = make_agent(cfg_for(algo))
    bad = START.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match=r"dims \[3\]"):
        agent.act(bad)
    with pytest.raises(ValueError, match=r"next_obs has non-finite values in dims \[3\]"):
        agent.observe(START, np.zeros(2), -1.0, bad)
    with pytest.raises(ValueError, match="shape"):
        agent.act(np.zeros(5))
    assert len(agent.buffer) == 0


def test_checkpoint_of_another_agent_is_refused(tmp_path):
    make_agent(cfg_for("mppi")).save(tmp_path / "m.pt")
    with pytest.raises(ValueError, match="mppi"):
        make_agent(cfg_for("sac")).load(tmp_path / "m.pt")


def test_buffer_holds_the_whole_run():
    agent = make_agent(cfg_for("mppi", **{"task.train_steps": 300_000}))
    assert agent.buffer.capacity >= 300_000


def test_cuda_without_gpu_is_a_clear_error():

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(ValueError, match="CUDA"):
        make_agent(cfg_for("mppi", **{"compute.device": "cuda"}))


def test_pd_baseline_from_factory():
    pytest.importorskip("shared.controllers")
    agent = make_agent(cfg_for("pd"))
    a = agent.act(START, explore=False)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1.0)


def test_planning_while_another_thread_trains_and_checkpoints(tmp_path):
    import threading

    agent = make_agent(cfg_for("maxdiff"))
    obs = run(agent, START.copy(), 20, learn=False)
    errors: list[BaseException] = []
    stop = threading.Event()

    def trainer():
        try:
            o = obs.copy()
            for i in range(15):
                a = np.zeros(2)
                nxt, r = toy_step(o, a)
                agent.observe(o, a, r, nxt)
                agent.update()
                if i % 5 == 0:
                    agent.save(tmp_path / "live.pt")
                o = nxt
        except BaseException as e:  # noqa: BLE001 - reported to the main thread
            errors.append(e)
        finally:
            stop.set()

    th = threading.Thread(target=trainer)
    th.start()
    try:
        n = 0
        while not stop.is_set() or n < 3:
            a = agent.act(obs)
            assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
            n += 1
    finally:
        th.join(timeout=60)
    assert not th.is_alive() and not errors
    fresh = make_agent(cfg_for("maxdiff"))
    fresh.load(tmp_path / "live.pt")  # a checkpoint taken mid-planning loads
    assert len(fresh.buffer) >= 21


def test_a_non_finite_loss_is_skipped_not_learned(monkeypatch):
    agent = make_agent(cfg_for("mppi"))
    run(agent, START.copy(), 20, learn=False)
    before = {k: v.clone() for k, v in agent.model.state_dict().items()}
    real = agent.model.loss

    def bad_loss(batch, gamma):
        loss, parts = real(batch, gamma)
        return loss * float("nan"), parts

    monkeypatch.setattr(agent.model, "loss", bad_loss)
    out = agent.update()
    assert out["skipped_nonfinite"] == 2.0
    after = agent.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if "mean" not in k and "std" not in k)
    assert np.all(np.isfinite(agent.act(START)))


@pytest.mark.parametrize("algo", ["mppi", "maxdiff"])
def test_the_agent_plans_whenever_asked_even_where_the_schedule_has_a_burst(algo):
    # bursts of random tilt are the run schedule's (services/supervisor/schedules.py), not the agent's
    agent = make_agent(cfg_for(algo, **{"task.burst_every_steps": 20, "task.burst_steps": 5}))
    obs = START.copy()
    for _ in range(30):
        a = agent.act(obs, explore=True)
        assert agent.last_effective_samples >= 1.0  # a plan behind every action
        nxt, r = toy_step(obs, a)
        agent.observe(obs, a, r, nxt)
        obs = nxt
    assert agent.steps_observed == 30


def test_the_agent_is_named_by_its_algorithm():
    from services.learner.mbrl import ModelBasedAgent

    cfg = cfg_for("mppi").learner
    assert ModelBasedAgent(cfg, algo="maxdiff").entropy and not ModelBasedAgent(cfg, algo="mppi").entropy
    with pytest.raises(ValueError, match="mppi or maxdiff"):
        ModelBasedAgent(cfg, algo="sac")



def _actions(cfg, steps=24):
    agent, obs, out = make_agent(cfg), START.copy(), []
    for _ in range(steps):
        a = agent.act(obs, explore=True)
        out.append(a)
        nxt, r = toy_step(obs, a)
        agent.observe(obs, a, r, nxt)
        agent.update()
        obs = nxt
    return np.array(out)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_a_reproduce_variants_setting_changes_only_the_algorithms_it_is_said_to_reach(variant):
    """reproduce's variants train no runs of the algorithms their setting does not reach, and use
    recommended's runs there instead: that holds only if those agents act the same with it."""
    sets = VARIANTS[variant][1]
    if not all(k.startswith("learner.") for k in sets):  # the task's or the reward's: every agent meets it
        assert VARIANT_REACH[variant] == ("mppi", "maxdiff", "sac")
        return
    for algo in ("mppi", "maxdiff", "sac"):
        same = np.array_equal(_actions(cfg_for(algo)), _actions(cfg_for(algo, **sets)))
        assert same != (algo in VARIANT_REACH[variant]), (variant, algo)
