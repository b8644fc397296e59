"""MPPI and MaxDiff planners on tiny analytic systems (seeded, no learned model)."""

import pytest
import torch

from services.learner.maxdiff import MaxDiff, trajectory_entropy
from services.learner.mppi import MPPI

pytestmark = pytest.mark.usefixtures("one_thread")


def integrator(x, u):
    return x + 0.1 * u  # x' = x + 0.1 u, one state per action dim


def quad_reward(target):
    return lambda x, u: -((x - target) ** 2).sum(-1) - 0.01 * (u**2).sum(-1)


def double_integrator(x, u, dt=0.1):
    p, v = x[:, 0], x[:, 1]
    v2 = v + dt * u[:, 0]
    return torch.stack([p + dt * v2, v2], -1)


def planner_args(seed=0, **kw):
    """A small planner on the integrator, driven to x = 1 (``kw`` overrides)."""
    return dict(
        nx=1,
        nu=1,
        horizon=10,
        samples=256,
        temperature=0.1,
        noise_std=0.5,
        noise_beta=0.5,
        dynamics=integrator,
        reward=quad_reward(torch.tensor([1.0])),
        seed=seed,
    ) | kw


def make(seed=0, **kw):
    return MPPI(**planner_args(seed, **kw))


def test_weights_sum_to_one_and_actions_stay_in_bounds():
    p = make(noise_std=3.0, u_min=-0.5, u_max=0.5, reward=lambda x, u: 100 * u.sum(-1))
    for _ in range(5):
        a = p.command(torch.zeros(1))
        assert abs(float(p.last_weights.sum()) - 1.0) < 1e-5
        assert (p.last_weights >= 0).all()
        assert -0.5 - 1e-6 <= float(a) <= 0.5 + 1e-6
        assert (p.nominal.abs() <= 0.5 + 1e-6).all()
    # the reward pays for large u: the planner pushes to the bound
    assert float(a) == pytest.approx(0.5, abs=1e-3)


def test_same_seed_same_plan_and_different_seed_differs():
    a = [make(seed=3).command(torch.zeros(1)) for _ in range(2)]
    b = make(seed=4).command(torch.zeros(1))
    assert torch.equal(a[0], a[1])
    assert not torch.equal(a[0], b)


def test_drives_integrator_to_target():
    p = make()
    x = torch.zeros(1)
    for _ in range(40):
        x = integrator(x[None], p.command(x)[None])[0]
    assert abs(float(x) - 1.0) < 0.05


def test_stabilises_double_integrator():
    p = make(
        seed=1,
        nx=2,
        horizon=20,
        samples=512,
        temperature=0.05,
        noise_std=1.0,
        noise_beta=0.3,
        dynamics=double_integrator,
        reward=lambda x, u: -(x[:, 0] ** 2) - 0.1 * x[:, 1] ** 2,
    )
    x = torch.tensor([1.0, 0.0])
    for _ in range(80):
        x = double_integrator(x[None], p.command(x)[None])[0]
    assert abs(float(x[0])) < 0.1 and abs(float(x[1])) < 0.2


def test_warm_start_shifts_nominal():
    p = make()
    p.command(torch.zeros(1))
    before = p.nominal.clone()
    assert float(before[-1]) == 0.0
    p.load_state_dict(p.state_dict())
    assert torch.equal(p.nominal, before)


def test_bad_construction_is_a_clear_error():
    with pytest.raises(ValueError, match="dynamics"):
        MPPI(nx=1, nu=1, horizon=5, samples=8, temperature=0.1, noise_std=0.1)
    with pytest.raises(ValueError, match="temperature"):
        make(temperature=0.0)


def test_entropy_larger_for_more_spread_trajectory():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(1, 20, 4, generator=g)
    tight, wide = trajectory_entropy(0.1 * base), trajectory_entropy(base)
    assert float(wide) > float(tight)
    # scaling every dim by 10 adds d·log(10) to ½·log det Σ (jitter aside)
    assert float(wide - tight) == pytest.approx(4 * torch.log(torch.tensor(10.0)).item(), rel=1e-3)
    with pytest.raises(ValueError, match="horizon"):
        trajectory_entropy(torch.randn(3, 4, 4))


def test_maxdiff_alpha_rewards_spread_and_zero_alpha_is_mppi():
    kw = planner_args(seed=5, reward=lambda x, u: torch.zeros(x.shape[0]), explore_dims=(0,))
    md = MaxDiff(**kw)
    mp = MPPI(**{k: v for k, v in kw.items() if k != "explore_dims"})
    assert torch.equal(md.command(torch.zeros(1), alpha=0.0), mp.command(torch.zeros(1)))
    # with only the entropy to gain, the chosen sequence moves the state more than the average sample
    md2 = MaxDiff(**kw)
    md2.command(torch.zeros(1), alpha=1.0)
    w = md2.last_weights
    ent = md2.last_scores
    assert float((w * ent).sum()) > float(ent.mean())
    with pytest.raises(ValueError, match="horizon"):
        MaxDiff(**{**kw, "horizon": 1})


def test_reset_after_a_plan_zeroes_the_nominal():
    p = make()
    p.command(torch.zeros(1))
    p.reset()
    assert float(p.nominal.abs().sum()) == 0.0
    assert p.command(torch.zeros(1)).shape == (1,)


def test_maxdiff_alpha_in_std_units_keeps_its_weight_whatever_the_reward_scale():
    kw = {k: v for k, v in planner_args(seed=5, explore_dims=(0,)).items() if k != "reward"}

    def planner(scale, units):
        return MaxDiff(reward=lambda x, u: scale * quad_reward(torch.tensor([1.0]))(x, u), alpha_units=units, **kw)

    # std units: the same plan for a reward 1000× larger (λ in score units scaled alike)
    a = planner(1.0, "std")
    b = MaxDiff(
        reward=lambda x, u: 1000 * quad_reward(torch.tensor([1.0]))(x, u),
        alpha_units="std",
        **{**kw, "temperature": 100.0},
    )
    assert torch.allclose(a.command(torch.zeros(1), alpha=1.0), b.command(torch.zeros(1), alpha=1.0), atol=1e-4)
    # score units: against a large reward the entropy moves nothing; in std units it does
    plain = MPPI(reward=lambda x, u: 1000 * quad_reward(torch.tensor([1.0]))(x, u), **{k: v for k, v in kw.items() if k != "explore_dims"})
    u_plain = plain.command(torch.zeros(1))
    assert torch.allclose(planner(1000.0, "score").command(torch.zeros(1), alpha=0.1), u_plain)
    assert not torch.allclose(planner(1000.0, "std").command(torch.zeros(1), alpha=0.1), u_plain)
    with pytest.raises(ValueError, match="alpha_units"):
        planner(1.0, "nats")
