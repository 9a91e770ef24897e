"""What the three variant scripts share (they are line-aligned copies): each test runs on each script."""

import csv
import json
import os
import subprocess
import sys

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
import tyro

from conftest import ONE_THREAD, ROOT, collect_episodes, load_script, one_line_error, write_d4rl

VARIANTS = ["rankirl_ml", "rankirl_rank", "rankirl_ml_rank"]
SMOKE = ["--iterations", "2", "--policy-steps", "10", "--rollout-batch-size", "128", "--eval-every", "1",
         "--eval-episodes", "2", "--num-expert-trajs", "5", "--no-cuda"]


@pytest.fixture(scope="module", params=VARIANTS)
def variant(request):
    return load_script(request.param)


@pytest.fixture(scope="module")
def world_model_file(tmp_path_factory, hopper_file):
    path = tmp_path_factory.mktemp("wm") / "hopper.pt"
    subprocess.run([sys.executable, "world_model.py", "--env", "hopper", "--dataset-path", hopper_file, "--save-path",
                    str(path),
                    "--max-epochs", "1", "--no-cuda", "--output-dir", str(path.parent)], cwd=ROOT, check=True,
                   capture_output=True, env=ONE_THREAD)
    return str(path)


class FixedEnsemble(torch.nn.Module):
    """Stands in for the world model: each member predicts a given change and log-variance."""

    def __init__(self, delta, logvar, elites=None):
        super().__init__()
        self.delta, self.logvar = torch.as_tensor(delta,
                                                  dtype=torch.float32), torch.as_tensor(logvar, dtype=torch.float32)
        self.elites = torch.arange(len(self.delta)) if elites is None else torch.tensor(elites)

    def forward(self, obs, act):  # [E, obs_dim] per member -> [E, B, obs_dim]
        shape = (len(self.delta), len(obs), obs.shape[-1])
        return self.delta[:, None].expand(shape), self.logvar[:, None].expand(shape)


def test_penalties_on_a_hand_made_ensemble(variant):
    obs, act = torch.zeros(4, 2), torch.zeros(4, 1)
    std = torch.tensor([[1.0, 1.0], [3.0, 4.0]])
    model = FixedEnsemble(torch.zeros(2, 2), 2 * std.log())
    _, u = variant.model_step(model, obs, act, "max-std")
    torch.testing.assert_close(u, torch.full((4,), 5.0))  # max(||(1, 1)||, ||(3, 4)||)
    # tiny sigmas, means 0 and 4 apart in each dim: the unbiased spread across members is 8 per dim (Offline ML-IRL's
    # torch.var), its root 2.83
    model = FixedEnsemble(torch.tensor([[0.0, 0.0], [4.0, 4.0]]), torch.full((2, 2), -40.0))
    next_obs, u = variant.model_step(model, obs, act, "ensemble-var")
    torch.testing.assert_close(u, torch.full((4,), 8.0))
    torch.testing.assert_close(variant.model_step(model, obs, act, "ensemble-std")[1], torch.full((4,), 8.0**0.5))
    # each next state is one member's sample
    assert ((next_obs.abs() < 1e-6).all(-1) | ((next_obs - 4).abs() < 1e-6).all(-1)).all()
    # ensemble-std is the mean over dims of each dim's std, not the root of ensemble-var: spreads 8 and 0 give 1.41,
    # not 2
    model = FixedEnsemble(torch.tensor([[0.0, 0.0], [4.0, 0.0]]), torch.full((2, 2), -40.0))
    torch.testing.assert_close(variant.model_step(model, obs, act, "ensemble-var")[1], torch.full((4,), 4.0))
    torch.testing.assert_close(variant.model_step(model, obs, act, "ensemble-std")[1], torch.full((4,), 8.0**0.5 / 2))
    # aleatoric part: sigma^2 = 4 in every member and no spread -> var 4, plus the draws' unbiased spread, E = 4
    model = FixedEnsemble(torch.zeros(3, 2), torch.full((3, 2), np.log(4.0)))
    torch.manual_seed(0)
    u = variant.model_step(model, torch.zeros(20000, 2), torch.zeros(20000, 1), "ensemble-var")[1]
    assert abs(u.mean().item() - 8.0) < 0.15
    # the aleatoric part is the members' mean sigma^2: 1 and 9 average 5, plus the two draws' spread, E = (1 + 9) / 2
    model = FixedEnsemble(torch.zeros(2, 2), torch.tensor([[0.0, 0.0], [np.log(9.0)] * 2]))
    torch.manual_seed(0)
    u = variant.model_step(model, torch.zeros(20000, 2), torch.zeros(20000, 1), "ensemble-var")[1]
    assert abs(u.mean().item() - 10.0) < 0.2


def test_next_states_come_from_the_elites_and_u_from_every_member_held(variant):
    obs, act = torch.zeros(2000, 2), torch.zeros(2000, 1)
    # member 1 is no elite: far off (100) and wide (std 3, 4); the elites 0 and 2 predict 0 and 2 with tiny sigmas
    model = FixedEnsemble(torch.tensor([[0.0, 0.0], [100.0, 100.0], [2.0, 2.0]]),
                          torch.tensor([[-40.0] * 2, [2 * np.log(3), 2 * np.log(4)], [-40.0] * 2]), elites=[0, 2])
    torch.manual_seed(0)
    next_obs, u = variant.model_step(model, obs, act, "max-std")
    on_elite = [((next_obs - value).abs() < 1e-6).all(-1) for value in (0.0, 2.0)]
    assert (on_elite[0] | on_elite[1]).all() and on_elite[0].float().mean().item() == pytest.approx(0.5, abs=0.05)
    torch.testing.assert_close(u, torch.full((2000,), 5.0))  # the non-elite's sigma counts in U


def test_penalty_members_all_keeps_the_ensemble_and_elites_drops_the_rest(variant, world_model_file, hopper_file):
    load = lambda members: variant.load_world_model(world_model_file, "hopper", 11, 3, torch.device("cpu"), hopper_file,
                                                    members)
    elites_only, full = load("elites"), load("all")
    assert full.layers[0].weight.shape[0] == 7 and len(full.elites) == 5 and len(set(full.elites.tolist())) == 5
    assert elites_only.layers[0].weight.shape[0] == 5 and elites_only.elites.tolist() == [0, 1, 2, 3, 4]
    for dropped, kept in zip(elites_only.layers, full.layers):
        assert torch.equal(dropped.weight, kept.weight[full.elites]) and torch.equal(dropped.bias,
                                                                                     kept.bias[full.elites])
    data = variant.load_dataset(hopper_file, "Hopper-v4")
    obs, act = torch.as_tensor(data["observations"][:500]), torch.as_tensor(data["actions"][:500])
    with torch.no_grad():
        sigma = torch.exp(0.5 * full(obs, act)[1]).norm(dim=-1)  # [7, 500]
    torch.testing.assert_close(variant.model_step(full, obs, act, "max-std")[1], sigma.amax(0))
    torch.testing.assert_close(variant.model_step(elites_only, obs, act, "max-std")[1], sigma[full.elites].amax(0))


def test_chunked_model_step_equals_the_plain_computation(variant):
    torch.manual_seed(0)
    model = variant.GaussianEnsemble(11, 3, num_members=5, num_elites=5, hidden_dim=32).eval().requires_grad_(False)
    obs, act = torch.randn(5000, 11), torch.randn(5000, 3)  # more rows than one chunk
    torch.manual_seed(1)
    next_obs, u = variant.model_step(model, obs, act, "max-std")
    torch.manual_seed(1)
    with torch.no_grad():
        mean, logvar = model(obs, act)
        std = torch.exp(0.5 * logvar)
        samples = obs + mean + std * torch.randn_like(mean)
        expected = samples[torch.randint(5, (5000,)), torch.arange(5000)]
    torch.testing.assert_close(next_obs, expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(u, std.norm(dim=-1).amax(0), rtol=0, atol=1e-6)


@pytest.mark.parametrize("env_name, env_id", [("hopper", "Hopper-v4"), ("walker2d", "Walker2d-v4"),
                                              ("halfcheetah", "HalfCheetah-v4")])
def test_termination_functions_agree_with_the_real_env(variant, env_name, env_id):
    episodes = collect_episodes(env_id, 3000, seed=3, max_episode_steps=200)
    next_obs = torch.as_tensor(np.array([s[2] for e in episodes for s in e]), dtype=torch.float32)
    terminated = np.array([s[4] for e in episodes for s in e])
    done = variant.TERMINATION_FNS[env_name](next_obs).numpy()
    np.testing.assert_array_equal(done, terminated)
    if env_name != "halfcheetah":
        assert terminated.sum() > 10  # the check saw real terminations


def test_termination_functions_end_diverged_states(variant):
    """Branches the env's rollouts never show: a non-finite state ends a branch in every env, and hopper's
    `|state| < 100` bound ends one whose height and angle are healthy."""
    healthy = {"hopper": [1.25, 0.0], "walker2d": [1.25, 0.0], "halfcheetah": [0.0, 0.0]}
    for env_name, done_fn in variant.TERMINATION_FNS.items():
        obs = torch.zeros(3, {"hopper": 11, "walker2d": 17, "halfcheetah": 17}[env_name])
        obs[:, :2] = torch.tensor(healthy[env_name])
        obs[1, 5], obs[2, 3] = float("nan"), float("inf")
        assert done_fn(obs).tolist() == [False, True, True], env_name
    obs = torch.zeros(2, 11)
    obs[:, 0], obs[1, 5] = 1.25, 150.0
    assert variant.hopper_done(obs).tolist() == [False, True]


def test_bf16_rollouts_keep_the_penalty_within_one_percent(variant, world_model_file, hopper_file):
    """--bf16-rollouts changes only the precision of the model's matmuls: on real states through a trained model, each
    penalty's mean and spread stay within 1% of fp32 and the next states within a small fraction of their scale."""
    data = variant.load_dataset(hopper_file, "Hopper-v4")
    obs, act = torch.as_tensor(data["observations"][:3000]), torch.as_tensor(data["actions"][:3000])
    model = variant.load_world_model(world_model_file, "hopper", 11, 3, torch.device("cpu"), hopper_file)
    for penalty in ("max-std", "ensemble-var", "ensemble-std"):
        torch.manual_seed(0)
        next32, u32 = variant.model_step(model, obs, act, penalty)
        torch.manual_seed(0)
        next16, u16 = variant.model_step(model, obs, act, penalty, bf16=True)
        assert next16.dtype == u16.dtype == torch.float32
        assert abs(u16.mean() / u32.mean() - 1) < 0.01 and abs(u16.std() / u32.std() - 1) < 0.01, penalty
        assert not torch.equal(u16, u32)  # the bf16 path did run in lower precision
        assert ((next16 - next32).abs().mean(0) < 0.01 * next32.std(0) + 1e-3).all()


def test_bf16_rollouts_keep_actions_and_penalties_close_to_fp32(variant, world_model_file, hopper_file):
    """Under --bf16-rollouts the actor's matmuls run in bf16 too: over a whole rollout from real states, the first
    actions (same noise) stay within 0.02 of fp32's and the penalty's mean within 1%."""
    data = variant.load_dataset(hopper_file, "Hopper-v4")
    obs = torch.as_tensor(data["observations"][:3000])
    model = variant.load_world_model(world_model_file, "hopper", 11, 3, torch.device("cpu"), hopper_file)
    torch.manual_seed(0)
    actor = variant.Actor(11, 3)
    runs = {}
    for bf16 in (False, True):
        torch.manual_seed(1)
        runs[bf16] = variant.rollout(actor, model, obs, 5, variant.hopper_done, "max-std", bf16)
    first32, first16 = runs[False]["actions"][:, 0], runs[True]["actions"][:, 0]
    assert (first16 - first32).abs().max() < 0.02 and not torch.equal(first16, first32)
    u32, u16 = (run["penalties"][run["mask"]] for run in (runs[False], runs[True]))
    assert abs(u16.mean() / u32.mean() - 1) < 0.01


def sac_networks(variant):
    return variant.Actor(11, 3), variant.TwinQ(11, 3), variant.TwinQ(11, 3)


def random_sac_batch(n, dones=None):
    """n random hopper-shaped transitions; without `dones`, a random tenth terminal (drawn last)."""
    batch = dict(observations=torch.randn(n, 11), actions=torch.rand(n, 3) * 2 - 1,
                 next_observations=torch.randn(n, 11),
                 rewards=torch.randn(n))
    batch["dones"] = (torch.rand(n) < 0.1).float() if dones is None else dones
    return batch


def test_reward_output_is_clamped(variant):
    net = variant.RewardNet(11, 3).eval()
    with torch.no_grad():
        net.net[-1].bias.fill_(100.0)
        assert (net(torch.randn(8, 14)) == 10).all()
        net.net[-1].bias.fill_(-100.0)
        assert (net(torch.randn(8, 14)) == -10).all()


def test_sac_update_lowers_critic_loss_on_a_fixed_batch(variant):
    torch.manual_seed(0)
    actor, qf, qf_target = sac_networks(variant)
    qf_target.load_state_dict(qf.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    optimizers = [torch.optim.Adam(m, lr=3e-4) for m in (actor.parameters(), qf.parameters(), [log_alpha])]
    batch = random_sac_batch(256)
    args = variant.Args()
    losses = [variant.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, args,
                                 -3.0)["qf_loss"].item() for _ in range(150)]
    assert np.mean(losses[-10:]) < 0.5 * losses[0], (losses[0], losses[-10:])
    # targets trail by Polyak averaging: target <- target + tau (online - target), after the critic's step
    before = [p.clone() for p in qf_target.parameters()]
    variant.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, args, -3.0)
    for old, online, new in zip(before, qf.parameters(), qf_target.parameters()):
        torch.testing.assert_close(new, old + args.tau * (online - old))
    assert not torch.equal(qf_target.layers[0].weight, qf.layers[0].weight)


def test_actor_samples_a_tanh_gaussian_with_its_log_density(variant):
    torch.manual_seed(0)
    actor, obs = variant.Actor(11, 3), torch.randn(500, 11)
    mean, log_std = actor(obs)
    torch.manual_seed(1)
    action, log_prob = actor.sample(obs)
    torch.manual_seed(1)
    u = mean + log_std.exp() * torch.randn_like(mean)  # the same draw
    torch.testing.assert_close(action, torch.tanh(u))
    # log pi(a|s) = log N(u; mean, std) - sum log(1 - tanh(u)^2), the change of variables a = tanh(u)
    expected = torch.distributions.Normal(mean,
                                          log_std.exp()).log_prob(u).sum(-1) - torch.log(1 - torch.tanh(u) ** 2).sum(-1)
    torch.testing.assert_close(log_prob, expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(actor.act(obs), torch.tanh(mean))  # evaluation: the mean action
    with torch.no_grad():  # log std is clamped to [-20, 2], as in the reference code
        actor.log_std.bias.fill_(10.0)
        assert actor(obs)[1].max().item() == 2.0
        actor.log_std.bias.fill_(-50.0)
        assert actor(obs)[1].min().item() == -20.0


def test_sac_critic_fits_the_soft_bellman_target_of_the_smaller_twin(variant):
    """With frozen target critics that output 1 and 5, a negligible temperature and gamma 0.5, the critics converge to
    r + gamma (1 - done) min(1, 5): the smaller twin's target, cut at terminal transitions."""
    torch.manual_seed(0)
    actor, qf, qf_target = sac_networks(variant)
    with torch.no_grad():
        qf_target.layers[-1].weight.zero_()
        qf_target.layers[-1].bias.copy_(torch.tensor([1.0, 5.0]).view(2, 1, 1))
    log_alpha = torch.full((1,), -30.0, requires_grad=True)
    optimizers = [torch.optim.Adam(actor.parameters(), lr=3e-4), torch.optim.Adam(qf.parameters(), lr=3e-3),
                  torch.optim.Adam([log_alpha], lr=0.0)]
    batch = random_sac_batch(32, dones=(torch.arange(32) % 2).float())
    args = variant.Args(gamma=0.5, tau=0.0)
    for _ in range(400):
        variant.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, args, -3.0)
    target = batch["rewards"] + 0.5 * (1 - batch["dones"]) * 1.0
    torch.testing.assert_close(qf(batch["observations"], batch["actions"]), target.expand(2, -1), rtol=0, atol=0.05)


def test_sac_critic_loss_is_the_soft_bellman_error_written_out(variant):
    """qf_loss = sum over the twins of mean_B (Q_i(s, a) - y)^2, y = r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log
    pi(a'|s')), a' ~ pi(s'), at alpha = e^0.5: the same noise drawn by hand (the first draw of the update)."""
    torch.manual_seed(0)
    actor, qf, qf_target = sac_networks(variant)
    log_alpha = torch.full((1,), 0.5, requires_grad=True)
    optimizers = [torch.optim.Adam(m, lr=0.0) for m in (actor.parameters(), qf.parameters(), [log_alpha])]
    batch = random_sac_batch(64, dones=(torch.arange(64) % 4 == 0).float())
    args = variant.Args()
    with torch.no_grad():
        torch.manual_seed(1)
        next_act, next_log_prob = actor.sample(batch["next_observations"])
        soft_value = qf_target(batch["next_observations"], next_act).min(0).values - np.exp(0.5) * next_log_prob
        y = batch["rewards"] + args.gamma * (1 - batch["dones"]) * soft_value
        expected = ((qf(batch["observations"], batch["actions"]) - y) ** 2).mean(1).sum()
    torch.manual_seed(1)
    info = variant.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, args, -3.0)
    torch.testing.assert_close(info["qf_loss"], expected)


def test_sac_actor_climbs_the_critic_and_the_temperature_tracks_the_entropy_target(variant):
    torch.manual_seed(0)
    actor, qf, qf_target = sac_networks(variant)
    batch = random_sac_batch(256, dones=torch.zeros(256))
    args = variant.Args()
    # above any tanh-Gaussian's entropy in 3 dims, and far below
    for target_entropy, direction in ((10.0, 1), (-100.0, -1)):
        log_alpha = torch.zeros(1, requires_grad=True)
        # a frozen critic
        optimizers = [torch.optim.Adam(actor.parameters(), lr=1e-3), torch.optim.Adam(qf.parameters(), lr=0.0),
                      torch.optim.Adam([log_alpha], lr=1e-2)]
        for _ in range(30):
            variant.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, args, target_entropy)
        # alpha rises when the entropy is below target
        assert direction * log_alpha.item() > 0.2, (target_entropy, log_alpha.item())
    # against the frozen critic at a small temperature, the actor climbs it: min Q at its deterministic action rises
    with torch.no_grad():
        qf.layers[-1].weight.mul_(100)  # a landscape with relief: an untrained critic's values span only about 0.1
    log_alpha = torch.full((1,), -10.0, requires_grad=True)
    optimizers = [torch.optim.Adam(actor.parameters(), lr=1e-3), torch.optim.Adam(qf.parameters(), lr=0.0),
                  torch.optim.Adam([log_alpha], lr=0.0)]
    q_of_actor = lambda: qf(batch["observations"], actor.act(batch["observations"])).min(0).values.mean().item()
    before = q_of_actor()
    losses = [variant.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, args, -3.0)["actor_loss"].item()
              for _ in range(100)]
    assert q_of_actor() > before + 1.0 and np.mean(losses[-10:]) < losses[0], (before, q_of_actor(), losses[0],
                                                                               losses[-10:])


def test_twin_critics_are_independent(variant):
    qf = variant.TwinQ(11, 3)
    obs, act = torch.randn(5, 11), torch.randn(5, 3)
    q = qf(obs, act)
    assert q.shape == (2, 5) and not torch.allclose(q[0], q[1])
    with torch.no_grad():
        for p in qf.parameters():  # change the second critic only: the first's values stay put
            p[1] += 1.0
    changed = qf(obs, act)
    assert torch.equal(changed[0], q[0]) and not torch.allclose(changed[1], q[1])


def test_rollout_respects_terminations_and_horizon(variant):
    """Hopper's height falls 0.1 a step from 1.25: the step that lands below 0.7 is the last one taken."""
    delta = torch.zeros(1, 11)
    delta[0, 0] = -0.1
    model = FixedEnsemble(delta, torch.full((1, 11), -40.0))
    start = torch.zeros(6, 11)
    start[:, 0] = torch.tensor([1.25, 1.25, 1.05, 0.85, 3.0, 3.0])  # the last two never fall below 0.7 within 10 steps
    actor = variant.Actor(11, 3)
    out = variant.rollout(actor, model, start, 10, variant.hopper_done, "max-std")
    assert out["observations"].shape == (6, 10, 11) and out["actions"].shape == (6, 10,
                                                                                 3) and out["mask"].shape == (6, 10)
    # from 1.25: heights 1.15 ... 0.65 after 6 steps -> 6 steps taken, the 6th terminal
    steps = out["mask"].sum(1).tolist()
    assert steps == [6, 6, 4, 2, 10, 10]
    for i, n in enumerate(steps):
        assert out["mask"][i, :n].all() and not out["mask"][i, n:].any()
        assert out["dones"][i, n - 1] == (n < 10) and not out["dones"][i, : n - 1].any()
        # frozen at its last state after it ended
        assert (out["observations"][i, n:] == out["observations"][i, n - 1]).all()
    torch.testing.assert_close(out["next_observations"][:, :, 0], out["observations"][:, :, 0] - 0.1)


def test_a_terminated_branch_stays_ended(variant):
    """Even where a later step of the model leaves the terminal set (a stochastic model can), the branch stays over."""
    calls = []

    def done_on_second_call(next_obs):
        calls.append(None)
        return torch.full((len(next_obs),), len(calls) == 2)

    model = FixedEnsemble(torch.zeros(1, 11), torch.full((1, 11), -40.0))
    out = variant.rollout(variant.Actor(11, 3), model, torch.zeros(4, 11), 5, done_on_second_call, "max-std")
    assert out["mask"].tolist() == [[True, True, False, False, False]] * 4


def test_model_buffer_keeps_the_newest(variant):
    buffer = variant.ModelBuffer(5, 2, 1, "cpu")
    for start in (0, 3):
        n = 3
        buffer.add(dict(observations=torch.arange(start, start + n).float()[:, None].expand(n, 2),
                        actions=torch.zeros(n, 1),
                        next_observations=torch.zeros(n, 2), dones=torch.zeros(n, dtype=torch.bool),
                        penalties=torch.zeros(n)))
    assert buffer.size == 5
    assert sorted(buffer.data["observations"][:, 0].tolist()) == [1, 2, 3, 4, 5]
    assert set(buffer.sample(100)["observations"][:, 0].tolist()) <= {1, 2, 3, 4, 5}
    # while it fills, it samples only the rows written so far
    filling = variant.ModelBuffer(10, 2, 1, "cpu")
    filling.add(dict(observations=torch.arange(1, 4).float()[:, None].expand(3, 2), actions=torch.zeros(3, 1),
                     next_observations=torch.zeros(3, 2), dones=torch.zeros(3, dtype=torch.bool),
                     penalties=torch.zeros(3)))
    assert set(filling.sample(1000)["observations"][:, 0].tolist()) == {1, 2, 3}


def test_sac_batch_labels_model_rows_with_the_penalty_and_real_rows_without(variant):
    n = 40  # dataset row i has observation (1000 + i, 0), terminal at every third; its stored rewards are NaN
    dataset = dict(observations=torch.stack([1000 + torch.arange(n).float(), torch.zeros(n)], 1),
                   actions=torch.zeros(n, 1),
                   next_observations=torch.full((n, 2), 7.0), terminals=torch.arange(n) % 3 == 0,
                   rewards=torch.full((n,), float("nan")))
    # model row j: observation (-j, 0), penalty 0.1 j, done at every other
    buffer = variant.ModelBuffer(30, 2, 1, "cpu")
    j = torch.arange(30)
    buffer.add(dict(observations=torch.stack([-j.float(), torch.zeros(30)], 1), actions=torch.ones(30, 1),
                    next_observations=torch.full((30, 2), 7.0), dones=j % 2 == 0, penalties=0.1 * j))
    def reward_net(sa):  # r(s, a) = 2 + a + s[1]: 2 on dataset rows, 3 on model rows (s'[1] = 7)
        return 2.0 + sa[:, 2] + sa[:, 1]

    torch.manual_seed(0)
    batch = variant.sac_batch(dataset, buffer, reward_net, 64, 8, penalty_coef=5.0)
    marker = batch["observations"][:, 0]
    # 8 real rows first, then 56 model rows
    assert len(marker) == 64 and (marker[:8] >= 1000).all() and (marker[8:] <= 0).all()
    real, model = (marker[:8] - 1000).long(), (-marker[8:]).long()
    torch.testing.assert_close(batch["rewards"][:8], torch.full((8,), 2.0))  # no penalty, and never the NaN rewards
    torch.testing.assert_close(batch["rewards"][8:], 3.0 - 5.0 * 0.1 * model.float())  # r - lambda U
    torch.testing.assert_close(batch["dones"], torch.cat([(real % 3 == 0).float(), (model % 2 == 0).float()]))
    assert len(set(model.tolist())) > 10  # drawn across the buffer


def test_evaluation_equals_a_hand_written_rollout(variant):
    torch.manual_seed(0)
    actor = variant.Actor(11, 3)
    returns, lengths = variant.evaluate(actor, "Hopper-v4", 2, seed=5)
    env = gym.make("Hopper-v4")
    for i in range(2):
        obs, _ = env.reset(seed=5 + i)
        total, steps, done = 0.0, 0, False
        while not done:
            with torch.no_grad():
                mean, _ = actor(torch.as_tensor(obs, dtype=torch.float32)[None])
            obs, r, terminated, truncated, _ = env.step(torch.tanh(mean)[0].numpy())
            total, steps, done = total + r, steps + 1, terminated or truncated
        assert returns[i] == pytest.approx(total, rel=1e-12) and lengths[i] == steps
    assert 0 < lengths.min() and lengths.max() < 1000  # an untrained hopper falls
    for env, (random_score, expert_score) in {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0),
                                               "walker2d": (1.629008, 4592.3)}.items():  # D4RL's reference returns
        np.testing.assert_allclose(variant.normalized_score(env, [random_score, expert_score]), [0.0, 100.0])


def test_evaluation_episodes_end_at_the_time_limit(variant, monkeypatch):
    make = gym.make
    monkeypatch.setattr(variant.gym, "make", lambda env_id: make(env_id, max_episode_steps=3))
    torch.manual_seed(0)
    _, lengths = variant.evaluate(variant.Actor(11, 3), "Hopper-v4", 2, seed=5)
    assert (np.asarray(lengths) == 3).all()  # truncated, as the real env's 1000-step limit truncates


def test_expert_trajectories(variant, hopper_expert_file):
    obs, act, mask = variant.load_expert_trajectories(hopper_expert_file, "Hopper-v4", 4, 30)
    assert obs.shape == (4, 30, 11) and act.shape == (4, 30, 3) and mask.shape == (4, 30)
    assert mask[:, 0].all() and (obs[~mask] == 0).all()
    lengths = mask.sum(1)
    assert (mask == (np.arange(30) < lengths[:, None])).all()  # real steps first, padding after
    with pytest.raises(SystemExit,
                       match=r"--num-expert-trajs 100000 asked for, but the file has only \d+ trajectories"):
        variant.load_expert_trajectories(hopper_expert_file, "Hopper-v4", 100000, 30)


def test_expert_trajectories_are_the_files_first_episodes(variant, hopper_file, hopper_episodes):
    obs, act, mask = variant.load_expert_trajectories(hopper_file, "Hopper-v4", 6, 30)
    for i, episode in enumerate(hopper_episodes[:6]):
        n = min(len(episode), 30)
        assert mask[i].sum() == n
        np.testing.assert_array_equal(obs[i, :n], np.array([step[0] for step in episode[:n]], np.float32))
        np.testing.assert_array_equal(act[i, :n], np.array([step[1] for step in episode[:n]], np.float32))
    assert (mask.sum(1) < 30).any()  # some end early: the split at terminals is exercised


def test_expert_trajectories_count_a_last_episode_without_an_end_flag(variant, tmp_path, hopper_episodes):
    episodes = hopper_episodes[:3]
    path = str(write_d4rl(tmp_path / "expert.hdf5", episodes))
    with h5py.File(path, "r+") as f:  # the file stops mid-episode: its last step has neither flag
        f["terminals"][-1], f["timeouts"][-1] = False, False
    obs, _, mask = variant.load_expert_trajectories(path, "Hopper-v4", 3, 1000)  # all of them, exactly
    n = len(episodes[2])
    assert mask[2].sum() == n
    np.testing.assert_array_equal(obs[2, :n], np.array([step[0] for step in episodes[2]], np.float32))
    with pytest.raises(SystemExit, match="--num-expert-trajs 4 asked for, but the file has only 3 trajectories"):
        variant.load_expert_trajectories(path, "Hopper-v4", 4, 1000)


def run_script(name, *flags, timeout=300):
    return subprocess.run([sys.executable, f"{name}.py", *flags], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=ONE_THREAD)


def read_progress(run_root):
    (run_dir,) = [d for d in os.listdir(run_root) if d.startswith("hopper-")]
    with open(os.path.join(run_root, run_dir, "progress.csv")) as f:
        return os.path.join(run_root, run_dir), list(csv.DictReader(f))


@pytest.mark.parametrize("expert_starts", [False, True])
def test_smoke_end_to_end_on_nan_reward_data(variant, expert_starts, tmp_path, hopper_file, hopper_expert_file,
                                             world_model_file):
    out = run_script(variant.__name__, "--env", "hopper", "--dataset-path", hopper_file, "--expert-dataset-path",
                     hopper_expert_file,
                     "--world-model-path", world_model_file, "--output-dir", str(tmp_path), *SMOKE,
                     # branches from expert states too, the penalty over the elites
                     *(["--expert-start-ratio", "0.5", "--penalty-members", "elites"] if expert_starts else []))
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"{variant.__name__}.py:" not in out.stderr, out.stderr[-3000:]  # no warning from the script's own lines
    run_dir, rows = read_progress(tmp_path)
    assert [int(r["iteration"]) for r in rows] == [1, 2] and int(rows[-1]["sac_updates"]) == 20
    assert all(np.isfinite(float(r["normalized_score"])) and np.isfinite(float(r["eval_return"])) for r in rows)
    assert all(1 <= float(r["episode_length"]) <= 1000 for r in rows)
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run_dir))
    with open(os.path.join(run_dir, "args.json")) as f:
        saved = json.load(f)
    assert saved["penalty_members"] == ("elites" if expert_starts else "all")
    assert saved["expert_start_ratio"] == (0.5 if expert_starts else 0.0)
    assert saved["rollout_length"] == 43 and saved["penalty"] == "max-std"  # task defaults resolved
    # the loss's schedule
    assert saved["reward_steps"] == 10
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    assert {"actor", "qf", "qf_target", "reward_net", "actor_optimizer", "q_optimizer", "alpha_optimizer",
            "reward_optimizer"} <= set(checkpoint)
    groups = checkpoint["reward_optimizer"]["param_groups"]
    assert [(g["lr"], g["weight_decay"]) for g in groups] == [(1e-4, 1e-3)]  # one group: the reward net's
    assert "final normalized score" in out.stdout.strip().splitlines()[-1]
    assert sum(line.startswith("iter ") and "min left" in line for line in out.stdout.splitlines()) == 2


def test_reward_every_and_expert_starts(tmp_path, hopper_file, hopper_expert_file, world_model_file):
    """Reward steps every 2nd iteration, half the branches from expert states, h = 1 (so each buffer row is a
    start state), evaluations every 2nd iteration and at the last. The main loop is the same line for line in all
    three scripts (test_scripts.py), so one runs it."""
    v = load_script("rankirl_rank")
    n_trajs, batch = 5, 128
    flags = ["--iterations", "3", "--policy-steps", "5", "--rollout-batch-size", str(batch), "--rollout-length", "1",
             "--eval-every", "2", "--eval-episodes", "1", "--num-expert-trajs", str(n_trajs), "--no-cuda"]
    out = run_script("rankirl_rank", "--env", "hopper", "--dataset-path", hopper_file, "--expert-dataset-path",
                     hopper_expert_file,
                     "--world-model-path", world_model_file, "--output-dir", str(tmp_path), "--reward-every", "2",
                     "--expert-start-ratio", "0.5", *flags)
    assert out.returncode == 0, out.stderr[-3000:]
    run_dir, rows = read_progress(tmp_path)
    assert [int(r["iteration"]) for r in rows] == [2, 3]  # every --eval-every 2, and the last iteration whatever it is
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    # reward steps on iterations 1 and 3 only: iteration 2 logs iteration 1's reward figures
    reward_logs = [line.split("| reward ")[1].split(" |")[0] for line in out.stdout.splitlines()
                   if line.startswith("iter ")]
    assert len(reward_logs) == 3 and reward_logs[1] == reward_logs[0] != reward_logs[2]
    expert = v.load_expert_trajectories(hopper_expert_file, "Hopper-v4", n_trajs, 200)
    expert_obs, _, expert_mask = (torch.as_tensor(x) for x in expert)
    obs_dim = expert_obs.shape[-1]
    # branch starts: per iteration, batch / 2 dataset states, then batch / 2 states of the expert's trajectories
    starts = checkpoint["model_buffer"]["observations"].reshape(3, batch, obs_dim)
    dataset_states, expert_states = v.load_dataset(hopper_file,
                                                   "Hopper-v4")["observations"], expert_obs[expert_mask].numpy()

    def rows_in(rows, table):
        return all((table == row).all(1).any() for row in rows.numpy())

    assert rows_in(starts[:, : batch // 2].reshape(-1, obs_dim), dataset_states)
    assert rows_in(starts[:, batch // 2 :].reshape(-1, obs_dim), expert_states)
    # the two sources do not overlap here
    assert not rows_in(starts[:, batch // 2 :].reshape(-1, obs_dim)[:1], dataset_states)


COUNT_ENV_STEPS = """
import atexit, runpy, sys
from gymnasium.envs.mujoco.hopper_v4 import HopperEnv
steps, step = [0], HopperEnv.step
HopperEnv.step = lambda self, action: steps.__setitem__(0, steps[0] + 1) or step(self, action)
atexit.register(lambda: print(f"real env steps: {steps[0]}", file=sys.stderr))
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_the_real_env_is_stepped_only_by_the_evaluations(tmp_path, hopper_file, hopper_expert_file, world_model_file):
    """The offline premise for the environment: every real step belongs to an evaluation episode."""
    out = subprocess.run([sys.executable, "-c", COUNT_ENV_STEPS, "rankirl_ml.py", "--env", "hopper", "--dataset-path",
                          hopper_file,
                          "--expert-dataset-path", hopper_expert_file, "--world-model-path", world_model_file,
                          "--output-dir", str(tmp_path), *SMOKE],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env=ONE_THREAD)
    assert out.returncode == 0, out.stderr[-3000:]
    steps = int(out.stderr.split("real env steps: ")[1].split()[0])
    _, rows = read_progress(tmp_path)
    episodes = int(SMOKE[SMOKE.index("--eval-episodes") + 1])
    assert len(rows) == 2 and steps == round(sum(float(r["episode_length"]) * episodes for r in rows)) > 0


def test_trains_the_world_model_when_missing(tmp_path, hopper_file, hopper_expert_file):
    out = run_script("rankirl_ml", "--env", "hopper", "--dataset-path", hopper_file, "--expert-dataset-path",
                     hopper_expert_file,
                     "--world-model-max-epochs", "1", "--output-dir", str(tmp_path), *SMOKE)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "training one with world_model.py" in out.stdout
    saved = torch.load(tmp_path / "world_models" / "hopper-medium-replay.pt", weights_only=True)
    assert saved["epochs"] == 1 and saved["env"] == "hopper"  # --world-model-max-epochs reached world_model.py
    assert len(read_progress(tmp_path)[1]) == 2


def test_a_world_model_of_other_data_loads_with_a_warning(variant, tmp_path, hopper_file, world_model_file, capsys):
    other = tmp_path / "other.hdf5"
    other.write_bytes(open(hopper_file, "rb").read())
    variant.load_world_model(world_model_file, "hopper", 11, 3, torch.device("cpu"), hopper_file)
    assert "warning" not in capsys.readouterr().out
    moved = tmp_path / "clone" / os.path.basename(hopper_file)  # the same file in a clone elsewhere: no warning
    moved.parent.mkdir()
    moved.write_bytes(open(hopper_file, "rb").read())
    variant.load_world_model(world_model_file, "hopper", 11, 3, torch.device("cpu"), str(moved))
    assert "warning" not in capsys.readouterr().out
    variant.load_world_model(world_model_file, "hopper", 11, 3, torch.device("cpu"), str(other))
    assert f"was trained on {os.path.abspath(hopper_file)}, not on this run's {other}" in capsys.readouterr().out


def _clean_error(out, *needles):
    assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("error: "), last  # the whole message on its last line
    for needle in needles:
        assert needle in last, (needle, last)


def test_bad_input_gives_clean_errors(tmp_path, hopper_file, hopper_expert_file, world_model_file):
    base = ["--env", "hopper", "--dataset-path", hopper_file, "--output-dir", str(tmp_path), *SMOKE]
    # on the command line: the last line of stderr, no traceback
    _clean_error(run_script("rankirl_ml", *base, "--expert-dataset-path", str(tmp_path / "no_expert.hdf5"),
                            "--world-model-path", world_model_file),
                 "no_expert.hdf5", "no such file")
    # the same SystemExit messages, raised in-process by the functions the main block calls first
    ml, rank, ml_rank = (load_script(name) for name in VARIANTS)
    with pytest.raises(SystemExit) as e:
        ml.load_expert_trajectories(hopper_expert_file, "Hopper-v4", 100000, 20)
    one_line_error(e, "--num-expert-trajs 100000", "has only")
    cases = [(ml, ["--rollout-length", "0"], "--rollout-length 0", "at least 1"),
             (ml, ["--real-ratio", "1.5"], "--real-ratio 1.5"),
             (ml, ["--expert-start-ratio", "-0.1"], "--expert-start-ratio -0.1", "[0, 1)"),
             (ml_rank, ["--reward-patience", "-1"], "--reward-patience -1", "at least 0"),
             (ml, ["--reward-l2", "-0.5"], "--reward-l2 -0.5", "at least 0"),  # no minimum: unbounded
             (ml_rank, ["--rank-coef", "-1"], "--rank-coef -1.0", "at least 0"),
             (ml, ["--cuda-graph-updates", "5"], "--cuda-graph-updates 5", "needs a CUDA device"),  # SMOKE: --no-cuda
             (rank, ["--cuda-graph-updates", "-1"], "--cuda-graph-updates -1"),
             (rank, ["--rank-levels", "1"], "--rank-levels 1", "at least 2"),
             (ml_rank, ["--rank-levels", "1"], "--rank-levels 1", "at least 2")]
    # counts a modulo divides by: a 0 must not reach the loop
    cases += [(rank, [flag, "0"], f"{flag} 0", "at least 1")
              for flag in ("--eval-every", "--save-every", "--reward-every")]
    for script, flags, *needles in cases:
        with pytest.raises(SystemExit) as e:
            script.resolve(tyro.cli(script.Args, args=base + flags))
        one_line_error(e, *needles)
    wm = load_script("world_model")
    other = str(tmp_path / "walker.pt")
    wm.save_world_model(other, wm.GaussianEnsemble(17, 6, hidden_dim=8), config=dict(obs_dim=17, act_dim=6,
                                                                                     num_members=7, num_elites=5,
                        hidden_dim=8, num_layers=4), env="walker2d")
    with pytest.raises(SystemExit) as e:
        ml.load_world_model(other, "hopper", 11, 3, torch.device("cpu"), hopper_file)
    one_line_error(e, "walker.pt", "walker2d", "not hopper")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit) as e:
        ml.load_world_model(str(corrupt), "hopper", 11, 3, torch.device("cpu"), hopper_file)
    one_line_error(e, "corrupt.pt", "not a rankirl world model")


# ---- CUDA: these run only where a GPU is (CI here has none); one command runs them and the GPU benchmark:
# python -m pytest tests -k cuda && python scripts/benchmark_speed.py --device cuda --json speed_gpu.json
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _cuda_sac_run(variant, graph_updates: int, replays: int, graph: bool):
    """(1 + replays) x graph_updates SAC updates from seed 0 on the GPU, as the main loop runs them: eagerly, or as a
    captured graph's warm-up and replays"""
    device = torch.device("cuda")
    torch.manual_seed(0)
    dataset = dict(observations=torch.randn(1000, 11, device=device),
                   actions=torch.rand(1000, 3, device=device) * 2 - 1,
                   next_observations=torch.randn(1000, 11, device=device),
                   terminals=(torch.rand(1000, device=device) < 0.05).float())
    buffer = variant.ModelBuffer(5000, 11, 3, device)
    buffer.add(dict(observations=torch.randn(3000, 11, device=device),
                    actions=torch.rand(3000, 3, device=device) * 2 - 1,
                    next_observations=torch.randn(3000, 11, device=device), dones=torch.zeros(3000, device=device),
                    penalties=torch.rand(3000, device=device)))
    actor, qf, qf_target = variant.Actor(11, 3).to(device), variant.TwinQ(11,
                                                                          3).to(device), variant.TwinQ(11, 3).to(device)
    qf_target.load_state_dict(qf.state_dict())
    reward_net = variant.RewardNet(11, 3).to(device).eval()
    log_alpha = torch.zeros(1, device=device, requires_grad=True)
    optimizers = [torch.optim.Adam(m, lr=3e-4, fused=True, capturable=True) for m in (actor.parameters(),
                                                                                      qf.parameters(), [log_alpha])]
    args = variant.Args()

    def policy_updates(n):
        for _ in range(n):
            info = variant.sac_update(variant.sac_batch(dataset, buffer, reward_net, 256, 12, 1.0), actor, qf,
                                      qf_target, log_alpha,
                                      *optimizers, args, -3.0)
        return info

    if graph:
        sac_graph, info = variant.capture_cuda_graph(lambda: policy_updates(graph_updates))
        for _ in range(replays):
            sac_graph.replay()
    else:
        info = policy_updates((1 + replays) * graph_updates)
    torch.cuda.synchronize()
    return info, [p.detach().clone() for m in (actor, qf, qf_target) for p in m.parameters()]


@needs_cuda
@pytest.mark.parametrize("replays", [0, 2])
def test_cuda_graph_sac_updates_match_eager_ones(variant, replays):
    """A 10-update graph's warm-up and replays are the updates, batches and noise of as many eager updates: the same
    losses (the warm-up's until a replay) and weights."""
    (info_eager, params_eager), (info_graph, params_graph) = (_cuda_sac_run(variant, 10, replays,
                                                                            graph) for graph in (False, True))
    for key in info_eager:
        assert torch.allclose(info_eager[key], info_graph[key], rtol=1e-4, atol=1e-5), key
    for a, b in zip(params_eager, params_graph):
        assert (a - b).abs().max() <= 1e-4 * a.abs().max() + 1e-6


@needs_cuda
def test_cuda_smoke_run_with_cuda_graphs(variant, tmp_path, hopper_file, hopper_expert_file, world_model_file):
    cuda_smoke = [a for a in SMOKE if a != "--no-cuda"] + ["--cuda", "--cuda-graph-updates", "5"]
    out = run_script(variant.__name__, "--env", "hopper", "--dataset-path", hopper_file, "--expert-dataset-path",
                     hopper_expert_file,
                     "--world-model-path", world_model_file, "--output-dir", str(tmp_path), *cuda_smoke)
    assert out.returncode == 0, out.stderr[-3000:]
    _, rows = read_progress(tmp_path)
    assert [int(r["iteration"]) for r in rows] == [1, 2] and int(rows[-1]["sac_updates"]) == 20
    assert all(np.isfinite(float(r["normalized_score"])) for r in rows)
    out = run_script(variant.__name__, "--env", "hopper", "--dataset-path", hopper_file, "--expert-dataset-path",
                     hopper_expert_file,
                     "--world-model-path", world_model_file, "--output-dir", str(tmp_path / "bad"), *cuda_smoke[:-1],
                     "3")
    _clean_error(out, "--cuda-graph-updates 3", "must divide --policy-steps 10")


@needs_cuda
def test_evaluate_takes_a_cuda_actor_scores_it_as_on_cpu_and_leaves_it_on_cuda(variant):
    torch.manual_seed(0)
    actor = variant.Actor(11, 3)
    cpu_returns, cpu_lengths = variant.evaluate(actor, "Hopper-v4", 2, seed=5)
    actor.cuda()
    cuda_returns, cuda_lengths = variant.evaluate(actor, "Hopper-v4", 2, seed=5)
    np.testing.assert_array_equal(cuda_returns, cpu_returns)
    np.testing.assert_array_equal(cuda_lengths, cpu_lengths)
    assert next(actor.parameters()).is_cuda  # evaluation leaves the training copy where it was


def test_a_crash_while_saving_leaves_the_previous_files_intact(variant, tmp_path, monkeypatch):
    checkpoint, progress = str(tmp_path / "checkpoint.pt"), str(tmp_path / "progress.csv")
    run = ({}, torch.zeros(1), variant.ModelBuffer(4, 1, 1, "cpu"), torch.device("cpu"))  # modules, log alpha, ...
    variant.save_run(checkpoint, *run, iteration=1)
    variant.write_csv(progress, [{"iteration": 1, "eval_return": 5.0}])

    def torn_save(state, path):  # half a file, then the process dies
        open(path, "wb").write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(variant.torch, "save", torn_save)
    with pytest.raises(KeyboardInterrupt):
        variant.save_run(checkpoint, *run, iteration=2)
    assert torch.load(checkpoint, weights_only=False)["iteration"] == 1

    class TornRow(dict):  # a row whose value fails to format halfway through the file
        def get(self, key, default=None):
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        variant.write_csv(progress, [{"iteration": 1, "eval_return": 5.0}, TornRow(iteration=2, eval_return=6.0)])
    with open(progress) as f:
        assert list(csv.DictReader(f)) == [{"iteration": "1", "eval_return": "5.0"}]


def _checkpoint_of_a_cpu_run(variant, tmp_path, capturable: bool) -> dict:
    """save_run's checkpoint of a CPU run whose SAC optimizer has stepped once (fused Adam, as the variants')."""
    torch.manual_seed(0)
    actor = variant.Actor(11, 3)
    optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True, capturable=capturable)
    actor(torch.randn(8, 11))[0].sum().backward()
    optimizer.step()
    path = str(tmp_path / "checkpoint.pt")
    variant.save_run(path, dict(actor=actor, actor_optimizer=optimizer), torch.zeros(1),
                     variant.ModelBuffer(4, 11, 3, "cpu"),
                     torch.device("cpu"), reward_info=dict(steps=1))
    return torch.load(path, weights_only=False)


def _restore(variant, checkpoint, device, capturable: bool):
    actor = variant.Actor(11, 3)
    optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True, capturable=capturable)
    variant.restore_run(checkpoint, dict(actor=actor, actor_optimizer=optimizer), torch.zeros(1),
                        variant.ModelBuffer(4, 11, 3, "cpu"), device)
    return optimizer


@pytest.mark.parametrize("saved, now", [(False, True), (True, False)])
def test_a_resume_keeps_the_optimizers_capturable_of_this_runs_cuda_graph_flag(variant, tmp_path, saved, now):
    """--cuda-graph-updates is not part of a run's identity: a run resumed with graphs after one without needs
    capturable optimizers (a restored capturable=False fails the first capture), and the other way round eager ones."""
    checkpoint = _checkpoint_of_a_cpu_run(variant, tmp_path, capturable=saved)
    optimizer = _restore(variant, checkpoint, torch.device("cpu"), capturable=now)
    assert [group["capturable"] for group in optimizer.param_groups] == [now]
    assert torch.equal(optimizer.state_dict()["state"][0]["exp_avg"],
                       checkpoint["actor_optimizer"]["state"][0]["exp_avg"])


def test_a_cpu_run_resumed_on_cuda_keeps_cudas_own_rng(variant, tmp_path, monkeypatch):
    """A CPU run's checkpoint has no CUDA RNG state (torch.cuda.set_rng_state(None) raises): resumed where CUDA is,
    CUDA's generator stays as seeded; a CUDA run's saved state is restored. (A device switch is not exact: another
    device draws other numbers.)"""
    restored = []
    monkeypatch.setattr(variant.torch.cuda, "set_rng_state", restored.append)
    checkpoint = _checkpoint_of_a_cpu_run(variant, tmp_path, capturable=False)
    assert checkpoint["rng"]["cuda"] is None
    _restore(variant, checkpoint, torch.device("cuda"), capturable=False)  # nothing else touches the device here
    assert restored == []
    checkpoint["rng"]["cuda"] = state = torch.zeros(16, dtype=torch.uint8)
    _restore(variant, checkpoint, torch.device("cuda"), capturable=False)
    assert len(restored) == 1 and restored[0] is state


def test_a_rollout_enters_the_model_buffer_through_one_index(variant):
    """add_rollout keeps each branch's steps up to its end, as the boolean mask would, with one nonzero (one sync on
    CUDA) for its five tensors instead of one each."""
    torch.manual_seed(0)
    rollout = dict(observations=torch.randn(6, 4, 11), actions=torch.rand(6, 4, 3),
                   next_observations=torch.randn(6, 4, 11),
                   dones=torch.rand(6, 4) < 0.3, penalties=torch.rand(6, 4), mask=torch.rand(6, 4) < 0.7)
    buffer, reference = variant.ModelBuffer(40, 11, 3, "cpu"), variant.ModelBuffer(40, 11, 3, "cpu")
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as profile:
        kept = buffer.add_rollout(rollout)
    reference.add({k: v[rollout["mask"]] for k, v in rollout.items() if k != "mask"})
    assert sum(e.count for e in profile.key_averages() if e.key == "aten::nonzero") == 1
    assert (buffer.size, buffer.position) == (reference.size, reference.position) == (int(rollout["mask"].sum()),) * 2
    for k in reference.data:
        assert torch.equal(buffer.data[k], reference.data[k]) and torch.equal(kept[k], rollout[k][rollout["mask"]]), k


def test_cuda_graph_updates_must_leave_a_capturing_iteration_a_replay(variant, monkeypatch):
    """A graph's warm-up runs its K updates eagerly, and each new buffer size recaptures: with K above half of
    --policy-steps an iteration that captures would replay nothing."""
    monkeypatch.setattr(variant.torch.cuda, "is_available", lambda: True)
    assert variant.resolve(variant.Args(cuda_graph_updates=50, policy_steps=100)).cuda_graph_updates == 50
    for k in (100,):
        with pytest.raises(SystemExit, match=f"--cuda-graph-updates {k}: at most half of --policy-steps 100"):
            variant.resolve(variant.Args(cuda_graph_updates=k, policy_steps=100))


def test_progress_csv_keeps_rows_from_before_a_new_column(variant, tmp_path):
    # a run resumed from an older checkpoint carries progress rows without the columns added since
    path = str(tmp_path / "progress.csv")
    variant.write_csv(path, [dict(iteration=5, eval_return=1.5), dict(iteration=10, eval_return=2.5,
                                                                      episode_length=7.0)])
    with open(path) as f:
        rows = list(csv.DictReader(f))
    assert rows == [dict(iteration="5", eval_return="1.5", episode_length=""), dict(iteration="10", eval_return="2.5",
                                                                                    episode_length="7.0")]
    assert os.listdir(tmp_path) == ["progress.csv"]


def test_sac_batch_draws_every_dataset_row_and_labels_without_a_graph(variant):
    """Real rows come from the whole dataset, its last row included, and the labels carry no autograd graph back into
    the reward net (they are computed under no_grad: SAC's targets are constants)."""
    n = 40
    dataset = dict(observations=torch.stack([torch.arange(n).float(), torch.zeros(n)], 1), actions=torch.zeros(n, 1),
                   next_observations=torch.zeros(n, 2), terminals=torch.zeros(n, dtype=torch.bool))
    buffer = variant.ModelBuffer(10, 2, 1, "cpu")
    buffer.add(dict(observations=-torch.ones(10, 2), actions=torch.zeros(10, 1), next_observations=torch.zeros(10, 2),
                    dones=torch.zeros(10, dtype=torch.bool), penalties=torch.ones(10)))
    reward_net = variant.RewardNet(2, 1).eval()
    torch.manual_seed(0)
    seen = set()
    for _ in range(100):
        batch = variant.sac_batch(dataset, buffer, reward_net, 16, 8, penalty_coef=1.0)
        seen |= set(batch["observations"][:8, 0].long().tolist())
        assert not batch["rewards"].requires_grad and batch["rewards"].grad_fn is None
    assert seen == set(range(n))


def test_expert_trajectories_split_at_timeouts(variant, tmp_path):
    """Episodes cut by a time limit end at their timeout flag, as terminated ones at their terminal flag; padding is 0
    in the actions as in the observations."""
    episodes = collect_episodes("Hopper-v4", 200, seed=4, max_episode_steps=7)
    path = str(write_d4rl(tmp_path / "expert.hdf5", episodes))
    with h5py.File(path, "r") as f:
        assert f["timeouts"][:-1].any()  # time limits inside the file, not only at its end
    obs, act, mask = variant.load_expert_trajectories(path, "Hopper-v4", 8, 10)
    for i, episode in enumerate(episodes[:8]):
        n = len(episode)
        assert mask[i].sum() == n <= 7
        np.testing.assert_array_equal(obs[i, :n], np.array([step[0] for step in episode], np.float32))
        np.testing.assert_array_equal(act[i, :n], np.array([step[1] for step in episode], np.float32))
    assert (~mask).any() and (act[~mask] == 0).all() and (obs[~mask] == 0).all()


RECORD_REWARD_UPDATES = """
import ast, json, sys, types
import torch
path, out = sys.argv[1], sys.argv[2]
sys.argv = [path] + sys.argv[3:]
tree = ast.parse(open(path).read(), path)
main = tree.body.pop()  # the `if __name__ == "__main__":` block, run below with two functions wrapped
module = types.ModuleType("__main__")
module.__file__ = path
sys.modules["__main__"] = module
ns = module.__dict__
exec(compile(tree, path, "exec"), ns)
calls, batches, update_reward, sac_batch = [], [], ns["update_reward"], ns["sac_batch"]

def recording_update(net, optimizer, agent_sa, agent_mask, expert_sa, expert_mask, steps, patience, args):
    obs_dim = ns["expert_obs"].shape[-1]
    calls.append(dict(steps=steps, patience=patience, shape=list(agent_sa.shape[:2]),
                      starts=torch.equal(agent_sa[:, 0, :obs_dim], ns["expert_obs"][:, 0]),
                      newest=agent_sa is ns["agent_sa"], first_steps=bool(agent_mask[:, 0].all()),
                      expert=expert_sa is ns["expert_sa"] and expert_mask is ns["expert_mask"],
                      any_end=bool((~expert_mask).any())))
    return update_reward(net, optimizer, agent_sa, agent_mask, expert_sa, expert_mask, steps, patience, args)

def recording_batch(dataset, buffer, reward_net, batch_size, num_real, penalty_coef):
    batches.append((batch_size, num_real))
    return sac_batch(dataset, buffer, reward_net, batch_size, num_real, penalty_coef)

ns["update_reward"], ns["sac_batch"] = recording_update, recording_batch
exec(compile(ast.Module(body=main.body, type_ignores=[]), path, "exec"), ns)
json.dump(dict(calls=calls, batches=sorted(set(batches))), open(out, "w"))
"""


def test_reward_update_refits_on_the_newest_rollouts_from_the_expert_starts(tmp_path, hopper_file,
                                                                            hopper_expert_file, world_model_file):
    """The reward update, as the main loop calls it: each iteration on that iteration's N agent rollouts only, row i
    started from expert trajectory i's first state, against all N demonstrations (their masks too), with the
    --reward-steps cap and the --reward-patience early stop; SAC's batches hold int(batch_size * real_ratio) dataset
    rows."""
    n_trajs = 5
    out = subprocess.run([sys.executable, "-c", RECORD_REWARD_UPDATES, "rankirl_rank.py", str(tmp_path / "calls.json"),
                          "--env", "hopper",
                          "--dataset-path", hopper_file, "--expert-dataset-path", hopper_expert_file,
                          "--world-model-path", world_model_file,
                          "--output-dir", str(tmp_path), "--iterations", "4", "--policy-steps", "2",
                          "--rollout-batch-size", "32", "--rollout-length", "2", "--eval-every", "4", "--eval-episodes",
                          "1",
                          "--num-expert-trajs", str(n_trajs), "--reward-horizon", "30", "--real-ratio", "0.25",
                          "--no-cuda"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env=ONE_THREAD)
    assert out.returncode == 0, out.stderr[-3000:]
    recorded = json.load(open(tmp_path / "calls.json"))
    calls = recorded["calls"]
    assert len(calls) == 4 and all(c["steps"] == 10 and c["patience"] == 3 for c in calls)  # the defaults
    assert all(c["shape"] == [n_trajs, 30] and c["starts"] and c["first_steps"] for c in calls)
    assert all(c["newest"] and c["expert"] for c in calls)
    assert any(c["any_end"] for c in calls)  # some demonstrations end within the horizon: the masks differ
    assert recorded["batches"] == [[256, 64]]


@pytest.mark.parametrize("env, dataset, expected", [
    # (rollout_length, penalty_coef, penalty, reward_steps, eval_env_id): Offline ML-IRL's per-task configs; expert data
    # borrows medium-expert's, random data medium-replay's
    ("hopper", "random", (43, 5.90, "max-std", 10, "Hopper-v4")),
    ("halfcheetah", "expert", (5, 4.56, "max-std", 10, "HalfCheetah-v4")),
    ("walker2d", "medium", (37, 0.99, "ensemble-std", 10, "Walker2d-v4")),
])
def test_task_defaults_resolve_per_env_and_dataset(tmp_path, env, dataset, expected):
    """The flags left to their per-task defaults, as args.json records them (written before any data is read: here the
    run stops at its missing dataset)."""
    out = run_script("rankirl_rank", "--env", env, "--dataset", dataset, "--dataset-path",
                     str(tmp_path / "none.hdf5"),
                     "--output-dir", str(tmp_path), "--no-cuda")
    _clean_error(out, "none.hdf5", "no such file")
    (run_dir,) = os.listdir(tmp_path)
    with open(tmp_path / run_dir / "args.json") as f:
        saved = json.load(f)
    assert (saved["rollout_length"], saved["penalty_coef"], saved["penalty"], saved["reward_steps"],
            saved["eval_env_id"]) == expected
