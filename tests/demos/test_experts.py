import pytest

from demos.experts import expert_success, make_expert


def _success_rate(task: str, seeds: range, noise: float = 0.0) -> float:
    return expert_success(task, len(seeds), noise=noise, seed0=seeds.start)[0]


def test_lift_expert_succeeds():
    assert _success_rate("lift", range(6)) == 1.0


@pytest.mark.parametrize("task", ["stack", "pick_place_can"])
def test_multi_stage_experts_succeed(task):
    assert _success_rate(task, range(3)) >= 2 / 3


def test_noisy_lift_expert_still_succeeds_mostly():
    assert _success_rate("lift", range(100, 106), noise=0.1) >= 5 / 6


def test_expert_actions_are_in_bounds(lift_env):
    expert = make_expert(lift_env, noise=2.0, seed=0)
    obs = lift_env.reset(seed=0)
    for _ in range(10):
        a = expert.act(obs)
        assert a.shape == (7,) and (abs(a) <= 1).all()
        obs = lift_env.step(a).obs
