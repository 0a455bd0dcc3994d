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


def test_lift_expert_recovers_from_its_premature_grasp(lift_env):
    """With ``mistakes=1`` every episode closes the gripper on nothing above the cube; the
    expert must see that the cube is not in its hand, open, grasp again and still lift it."""
    for seed in range(3):
        expert = make_expert(lift_env, seed=seed, mistakes=1.0)
        obs = lift_env.reset(seed=seed)
        expert.reset()
        phases, grasp_heights = [], []
        while True:
            before = expert.phase.name
            a = expert.act(obs)
            r = lift_env.step(a)
            if expert.phase.name != before:
                phases.append(expert.phase.name)
                if expert.phase.name == "grasp":
                    d = lift_env.spec.split_obs(obs)
                    grasp_heights.append(d["robot0_eef_pos"][2] - d["cube_pos"][2])
            obs = r.obs
            if r.terminated or r.truncated:
                break
        assert r.success, f"seed {seed}: {phases}"
        assert phases.count("grasp") == 2, f"seed {seed}: one missed and one real grasp, {phases}"
        assert grasp_heights[0] > 0.035 > grasp_heights[1], grasp_heights
