"""The one section where the variants differ: their reward losses."""

import numpy as np
import pytest
import torch

from conftest import load_script

ml, rank, ml_rank = (load_script(name) for name in ("rankirl_ml", "rankirl_rank", "rankirl_ml_rank"))


def fixed_trajectories(n=8, horizon=25, dim=14, seed=0):
    """Agent and expert (s, a) of distinct distributions, with some agent branches cut short."""
    g = torch.Generator().manual_seed(seed)
    agent = torch.randn(n, horizon, dim, generator=g)
    expert = torch.randn(n, horizon, dim, generator=g) + 1.5
    agent_mask = torch.arange(horizon)[None] < torch.randint(5, horizon + 1, (n, 1), generator=g)
    return agent, agent_mask, expert, torch.ones(n, horizon, dtype=torch.bool)


class Fixed:
    """A fixed reward r(s, a) = fn(sa), called as the losses call a reward net."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, sa):
        return self.fn(sa)


def loss_of(module, net, agent, agent_mask, expert, expert_mask, args):
    """A variant's reward loss on these steps, as update_reward calls it: its inputs gathered, then the loss."""
    return module.reward_loss(net, module.reward_inputs(agent, agent_mask, expert, expert_mask, args), args)


def level_means(module, net, agent, agent_mask, expert, args):
    pair = agent_mask
    with torch.no_grad():
        return [net(module.mixup(agent[pair], expert[pair],
                                 1 - a)).mean().item() for a in np.linspace(0, 1, args.rank_levels)]


@pytest.mark.parametrize("module", [rank, ml_rank])
def test_the_papers_worked_example(module):
    mixed = module.mixup(torch.tensor([0.0, 1.0]), torch.tensor([2.0, 1.0]), 0.2)
    torch.testing.assert_close(mixed, torch.tensor([1.6, 1.0]))
    targets = module.rank_targets(6, k=10.0, beta=0.0)  # alpha = 1 - lambda = 0.8 is the fifth of six levels
    assert targets[4].item() == pytest.approx(0.8 * 10)


@pytest.mark.parametrize("module", [rank, ml_rank])
def test_exp_beta_target_family(module):
    k = 10.0
    for beta in (-2.0, -1.0, 0.0, 1.0):
        t = module.rank_targets(6, k, beta)
        assert t.shape == (6,) and t[0].item() == 0.0 and t[-1].item() == pytest.approx(k)
        assert (torch.diff(t) > 0).all()  # monotone
    np.testing.assert_allclose(module.rank_targets(6, k, 0.0).numpy(), k * np.linspace(0, 1, 6), rtol=1e-6)
    # the limit
    np.testing.assert_allclose(module.rank_targets(6, k, 1e-7).numpy(), k * np.linspace(0, 1, 6), atol=1e-4)
    concave = module.rank_targets(6, k, -1.0)
    assert (concave[1:-1] > k * torch.linspace(0, 1, 6)[1:-1]).all()  # above the chord
    assert (torch.diff(torch.diff(concave)) < 0).all()  # shrinking increments
    # the formula itself at alpha = 0.4
    assert concave[2].item() == pytest.approx(k * np.expm1(-0.4) / np.expm1(-1.0), rel=1e-6)


@pytest.mark.parametrize("beta", [0.0, -1.0])
def test_ranking_loss_is_zero_when_the_reward_equals_the_targets(beta):
    """Feature 0 is the expert's share: 0 for the agent, 1 for the expert, alpha for a mix; r = k(feature 0)."""
    args = rank.Args(rank_beta=beta)
    agent, expert = torch.zeros(3, 10, 4), torch.zeros(3, 10, 4)
    expert[..., 0] = 1.0
    mask = torch.ones(3, 10, dtype=torch.bool)
    k = args.rank_k
    reward = (lambda sa: k * sa[:, 0]) if beta == 0 else (lambda sa: k * torch.expm1(beta * sa[:, 0]) / np.expm1(beta))
    loss, r_agent, r_expert = loss_of(rank, Fixed(reward), agent, mask, expert, mask, args)
    assert loss.item() == pytest.approx(0.0, abs=1e-9)
    assert r_agent.item() == 0.0 and r_expert.item() == pytest.approx(k)
    # off by one everywhere: every level's squared error is 1
    loss = loss_of(rank, Fixed(lambda sa: reward(sa) + 1), agent, mask, expert, mask, args)[0]
    assert loss.item() == pytest.approx(1.0, rel=1e-5)


@pytest.mark.parametrize("module", [rank, ml_rank])
def test_reward_steps_lower_the_loss_and_order_the_levels(module):
    torch.manual_seed(0)
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    args = module.Args()
    net = module.RewardNet(14, 0).eval()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    with torch.no_grad():
        loss_before = loss_of(rank, net.train(), agent, agent_mask, expert, expert_mask, args)[0].item()
        own_before = loss_of(module, net, agent, agent_mask, expert, expert_mask, args)[0].item()
    module.update_reward(net, optimizer, agent, agent_mask, expert, expert_mask, 150, None, args)
    with torch.no_grad():
        loss_after = loss_of(rank, net.train(), agent, agent_mask, expert, expert_mask, args)[0].item()
        own_after = loss_of(module, net, agent, agent_mask, expert, expert_mask, args)[0].item()
    assert loss_after < 0.2 * loss_before, (loss_before, loss_after)  # the ranking term falls in both
    assert own_after < own_before - 1, (own_before, own_after)  # and the variant's own loss
    net.eval()
    after = level_means(module, net, agent, agent_mask, expert, args)
    assert all(a < b for a, b in zip(after, after[1:])), after  # agent < mixes (in order) < expert
    assert after[-1] - after[0] > 0.5 * args.rank_k


def test_pal_update_stops_early_on_the_held_out_loss():
    torch.manual_seed(0)
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    args = rank.Args()
    net = rank.RewardNet(14, 0)
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-2)  # large steps: the held-out loss soon stops falling
    calls, masks = [], {}  # each loss evaluation: the agent mask its inputs came from, training or not, mode, loss
    reward_inputs, reward_loss = rank.reward_inputs, rank.reward_loss

    def recording_inputs(agent_sa, a_mask, expert_sa, e_mask, loss_args):
        inputs = reward_inputs(agent_sa, a_mask, expert_sa, e_mask, loss_args)
        masks[id(inputs)] = a_mask.clone()
        return inputs

    def recording_loss(reward_net, inputs, loss_args):
        out = reward_loss(reward_net, inputs, loss_args)
        calls.append((masks[id(inputs)], torch.is_grad_enabled(), reward_net.training, out[0].item()))
        return out

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(rank, "reward_inputs", recording_inputs)
        patch.setattr(rank, "reward_loss", recording_loss)
        info = rank.update_reward(net, optimizer, agent, agent_mask, expert, expert_mask, 2000, 3, args)
    assert 3 < info["steps"] < 2000
    train, held_out = [c for c in calls if c[1]], [c for c in calls if not c[1]]
    assert len(train) == len(held_out) == info["steps"]
    # it stops exactly `patience` steps after the best held-out loss, measured in eval mode on steps it never fits
    losses = [c[3] for c in held_out]
    assert info["steps"] == int(np.argmin(losses)) + 1 + 3
    assert all(c[2] for c in train) and not any(c[2] for c in held_out)
    assert held_out[0][0].any() and not (train[0][0] & held_out[0][0]).any()
    assert ((train[0][0] | held_out[0][0]) == agent_mask).all()


@pytest.mark.parametrize("module", [ml, rank, ml_rank])
def test_pal_update_without_a_held_out_pair_fits_on_all_steps(module, monkeypatch):
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    real_rand = torch.rand
    monkeypatch.setattr(torch, "rand", lambda *a, **k: real_rand(*a, **k) + 1)  # a draw that holds no step out
    net = module.RewardNet(14, 0)
    info = module.update_reward(net, torch.optim.Adam(net.parameters()), agent, agent_mask, expert, expert_mask, 20, 3,
                                module.Args())
    assert info["steps"] == 20 and torch.isfinite(info["reward_loss"])  # not stopped by a NaN held-out loss


@pytest.mark.parametrize("module", [ml, rank, ml_rank])
def test_pal_update_holding_out_no_pair_fits_on_all_steps(module, monkeypatch):
    # the expert's demos are 2 steps here: the draw holds out only later steps, where the agent has no expert pair
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    agent_mask[:] = True
    expert_mask[:, 2:] = False
    monkeypatch.setattr(torch, "rand", lambda shape, **k: (torch.arange(shape[-1]) < 2).float().expand(shape).clone())
    net = module.RewardNet(14, 0)
    info = module.update_reward(net, torch.optim.Adam(net.parameters()), agent, agent_mask, expert, expert_mask, 20, 3,
                                module.Args())
    assert info["steps"] == 20 and torch.isfinite(info["reward_loss"])  # an expert-free held-out set would be NaN


@pytest.mark.parametrize("module", [rank, ml_rank])
def test_ranking_loss_written_out_on_padded_demonstrations(module):
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    expert_mask[:, 20:] = False  # demos shorter than the horizon: their padding must never be read
    expert[~expert_mask] = float("nan")
    args = module.Args()
    net = Fixed(lambda sa: sa[:, 0] + 2 * sa[:, 1])  # any function of (s, a) will do
    loss, r_agent, r_expert = module.ranking_loss(net, module.reward_inputs(agent, agent_mask, expert, expert_mask,
                                                                            args))
    targets = module.rank_targets(args.rank_levels, args.rank_k, args.rank_beta)
    pair = agent_mask & expert_mask
    levels = [((net(agent[agent_mask]) - targets[0]) ** 2).mean()]
    for i, alpha in enumerate(np.linspace(0, 1, args.rank_levels)[1:-1], start=1):  # alpha: the expert's share
        levels.append(((net((1 - alpha) * agent[pair] + alpha * expert[pair]) - targets[i]) ** 2).mean())
    levels.append(((net(expert[expert_mask]) - targets[-1]) ** 2).mean())
    torch.testing.assert_close(loss, torch.stack(levels).mean())
    torch.testing.assert_close(r_expert, net(expert[expert_mask]))


def test_one_ml_step_raises_expert_reward_relative_to_agent():
    torch.manual_seed(0)
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    args = ml.Args(reward_l2=0.0)  # eq. 3 alone
    net = ml.RewardNet(14, 0)
    optimizer = torch.optim.Adam(net.parameters(), lr=args.reward_lr, weight_decay=args.reward_weight_decay)

    def gap():
        with torch.no_grad():
            _, r_agent, r_expert = loss_of(ml, net.train(), agent, agent_mask, expert, expert_mask, args)
        return (r_expert - r_agent).item()

    before = gap()
    info = ml.update_reward(net, optimizer, agent, agent_mask, expert, expert_mask, 1, None, args)
    assert info["steps"] == 1
    assert gap() > before
    assert info["reward_loss"].item() == pytest.approx(info["agent_mean"].item() - info["expert_mean"].item())


def test_reward_l2_gives_the_ml_loss_its_minimum_at_agent_0_and_expert_1_over_c():
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    constant = lambda value: Fixed(lambda sa: torch.full((len(sa),), value))
    loss = loss_of(ml, constant(2.0), agent, agent_mask, expert, expert_mask, ml.Args(reward_l2=0.1))[0]
    assert loss.item() == pytest.approx(0.1 * 2 * (2.0 - 5.0) ** 2)  # the ML part is 0 for a constant reward
    means = {}
    for c in (0.0, 0.2):  # 0.2, not the default 0.1, so that the expert's optimum 1/c = 5 lies inside the clamp
        torch.manual_seed(0)
        net = ml.RewardNet(14, 0)
        optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
        info = ml.update_reward(net, optimizer, agent, agent_mask, expert, expert_mask, 300, None,
                                ml.Args(reward_l2=c))
        means[c] = info["agent_mean"].item(), info["expert_mean"].item()
    assert means[0.0][0] < -9.5 and means[0.0][1] > 9.5  # no minimum: both run to the clamp
    # not negative where the agent goes: a negative reward would make ending an episode better than living
    assert means[0.2][0] == pytest.approx(0, abs=0.3) and means[0.2][1] == pytest.approx(5, abs=0.3)


def test_ml_plus_rank_minimum_is_shifted_below_the_agents_target():
    """The ML term's constant pull moves each sample's optimum by levels / (2 rank_coef): agent 0 - 1, expert k + 1
    at 6 levels and rank_coef 3, inside the clamp (at the defaults: agent -3, expert 13 cut to 10)."""
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    torch.manual_seed(0)
    net = ml_rank.RewardNet(14, 0)
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
    info = ml_rank.update_reward(net, optimizer, agent, agent_mask, expert, expert_mask, 300, None,
                                 ml_rank.Args(rank_coef=3.0, rank_k=5.0))
    assert info["agent_mean"].item() == pytest.approx(-1, abs=0.1)
    assert info["expert_mean"].item() == pytest.approx(6, abs=0.1)


def test_ml_plus_rank_is_the_sum():
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    args = ml_rank.Args(rank_coef=0.5)
    net = Fixed(lambda sa: sa[:, 0] + 0.1 * sa[:, 1])  # any fixed reward
    # eq. 3 alone: the ranking term bounds it
    ml_part = loss_of(ml, net, agent, agent_mask, expert, expert_mask, ml.Args(reward_l2=0.0))[0]
    rank_part = loss_of(rank, net, agent, agent_mask, expert, expert_mask, args)[0]
    total = loss_of(ml_rank, net, agent, agent_mask, expert, expert_mask, args)[0]
    assert total.item() == pytest.approx((ml_part + 0.5 * rank_part).item(), rel=1e-6)


def test_ml_loss_written_out_on_padded_demonstrations():
    g = torch.Generator().manual_seed(0)
    agent, expert = torch.randn(4, 6, 14, generator=g), torch.randn(4, 6, 14, generator=g)
    agent_mask = torch.rand(4, 6, generator=g) < 0.7
    expert_mask = torch.ones(4, 6, dtype=torch.bool)
    expert_mask[:, 4:] = False
    expert[~expert_mask] = float("nan")  # padding must never be read
    loss, _, _ = loss_of(ml, Fixed(lambda sa: sa[:, 0]), agent, agent_mask, expert, expert_mask, ml.Args(reward_l2=0.1))
    a, e = agent[agent_mask][:, 0], expert[expert_mask][:, 0]  # eq. 3, plus c (r - m)^2 on both sides, m = 1 / (2c) = 5
    torch.testing.assert_close(loss, a.mean() - e.mean() + 0.1 * ((a - 5).pow(2).mean() + (e - 5).pow(2).mean()))


def test_ml_loss_evaluates_agent_and_expert_in_one_batch_norm_pass():
    torch.manual_seed(0)
    net = ml.RewardNet(14, 0).train()
    agent, expert = torch.randn(3, 5, 14), torch.randn(3, 5, 14) + 2
    mask = torch.ones(3, 5, dtype=torch.bool)
    _, agent_mean, expert_mean = loss_of(ml, net, agent, mask, expert, mask, ml.Args())
    both = net(torch.cat([agent[mask], expert[mask]]))  # normalized together: separate passes would differ
    torch.testing.assert_close(agent_mean, both[:15].mean())
    torch.testing.assert_close(expert_mean, both[15:].mean())


@pytest.mark.parametrize("module", [rank, ml_rank])
def test_exp_beta_targets_are_convex_above_beta_zero(module):
    """beta > 0 is the exp-beta formula too, not the linear case: below the chord, with growing increments."""
    k = 10.0
    convex = module.rank_targets(6, k, 1.0)
    assert (convex[1:-1] < k * torch.linspace(0, 1, 6)[1:-1]).all()
    assert (torch.diff(torch.diff(convex)) > 0).all()
    assert convex[2].item() == pytest.approx(k * np.expm1(0.4) / np.expm1(1.0), rel=1e-6)


@pytest.mark.parametrize("module", [rank, ml_rank])
def test_default_targets_are_rank_games_for_mujoco(module):
    """The defaults: k = 10, beta = -1 (rank-game's choice on MuJoCo locomotion), 6 levels agent to expert."""
    args = module.Args()
    alpha = np.linspace(0, 1, 6)
    np.testing.assert_allclose(module.rank_targets(args.rank_levels, args.rank_k, args.rank_beta).numpy(),
                               10 * np.expm1(-alpha) / np.expm1(-1.0), rtol=1e-6)


def test_ml_plus_rank_weighs_the_two_terms_equally_by_default():
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    net = Fixed(lambda sa: sa[:, 0] + 0.1 * sa[:, 1])
    args = ml_rank.Args()
    ml_part = loss_of(ml, net, agent, agent_mask, expert, expert_mask, ml.Args(reward_l2=0.0))[0]
    rank_part = loss_of(rank, net, agent, agent_mask, expert, expert_mask, args)[0]
    total = loss_of(ml_rank, net, agent, agent_mask, expert, expert_mask, args)[0]
    assert total.item() == pytest.approx((ml_part + rank_part).item(), rel=1e-6)


@pytest.mark.parametrize("module", [ml, rank, ml_rank])
def test_pal_holds_out_a_fifth_of_both_sides_and_the_reward_ends_in_eval_mode(module):
    """The held-out fifth is out of the fit for the agent's and the expert's steps alike; every update, with a held-out
    set or none, hands the policy a reward in eval mode (batch norm on its running statistics)."""
    torch.manual_seed(0)
    agent, agent_mask, expert, expert_mask = fixed_trajectories(n=32, horizon=50)
    args = module.Args()
    calls, masks = [], {}  # each loss evaluation: (agent mask, expert mask) of its inputs, training or held out
    reward_inputs, reward_loss = module.reward_inputs, module.reward_loss

    def recording_inputs(agent_sa, a_mask, expert_sa, e_mask, loss_args):
        inputs = reward_inputs(agent_sa, a_mask, expert_sa, e_mask, loss_args)
        masks[id(inputs)] = a_mask.clone(), e_mask.clone()
        return inputs

    def recording_loss(reward_net, inputs, loss_args):
        calls.append((*masks[id(inputs)], torch.is_grad_enabled()))
        return reward_loss(reward_net, inputs, loss_args)

    net = module.RewardNet(14, 0)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(module, "reward_inputs", recording_inputs)
        patch.setattr(module, "reward_loss", recording_loss)
        module.update_reward(net, torch.optim.Adam(net.parameters(), lr=1e-3), agent, agent_mask, expert, expert_mask,
                             3, 3, args)
    (train_agent, train_expert, _), (held_agent, held_expert, _) = calls[0], calls[1]
    assert calls[0][2] and not calls[1][2]
    assert not (train_expert & held_expert).any() and ((train_expert | held_expert) == expert_mask).all()
    assert ((train_agent | held_agent) == agent_mask).all()
    fraction = held_expert.sum().item() / expert_mask.sum().item()
    assert 0.15 < fraction < 0.25, fraction  # a fifth, of 1600 expert steps
    assert not net.training
    net.train()
    info = module.update_reward(net, torch.optim.Adam(net.parameters(), lr=1e-3), agent, agent_mask, expert,
                                expert_mask, 2, None, args)
    assert info["steps"] == 2 and not net.training


@pytest.mark.parametrize("module", [ml, rank, ml_rank])
def test_a_pal_reward_update_gathers_its_inputs_once_not_per_step(module, monkeypatch):
    """On CUDA each boolean-mask gather (nonzero) and host-to-device copy is a host sync: the masks and targets hold for
    the whole update, so they are gathered and built once (fit and held out), whatever its steps; the numbers are
    those of a loss taken on the masks directly (test_ranking_loss_written_out_on_padded_demonstrations)."""
    agent, agent_mask, expert, expert_mask = fixed_trajectories()
    built, counts = [], {}
    if hasattr(module, "rank_targets"):
        rank_targets = module.rank_targets
        monkeypatch.setattr(module, "rank_targets", lambda *a: built.append(1) or rank_targets(*a))
    for steps in (2, 6):  # patience 100: every step taken, each with its held-out loss
        torch.manual_seed(0)
        net = module.RewardNet(14, 0)
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as profile:
            info = module.update_reward(net, torch.optim.Adam(net.parameters()), agent, agent_mask, expert, expert_mask,
                                        steps, 100, module.Args())
        assert info["steps"] == steps
        counts[steps] = {e.key: e.count for e in profile.key_averages()}
    assert counts[2]["aten::nonzero"] == counts[6]["aten::nonzero"] > 0  # no gather per step
    assert built == ([1, 1] * 2 if hasattr(module, "rank_targets") else [])  # targets: fit and held out, per update
