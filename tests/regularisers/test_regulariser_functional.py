"""The plain-PyTorch penalty functions against torch.distributions and brute-force autograd."""

from __future__ import annotations

import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import Actor
from torch import nn
from torch.distributions import Categorical, Independent, Normal, kl_divergence

from forgetting_bench.regularisers import functional
from forgetting_bench.regularisers.functional import (
    CategoricalParams,
    GaussianParams,
    SB3PolicyPath,
    categorical_kl,
    diag_gaussian_kl,
    fisher_diagonal,
    kl,
    l2_penalty,
    sb3_dist_params,
    sb3_gaussian_params,
)


def test_diag_gaussian_kl_matches_torch_distributions() -> None:
    gen = torch.Generator().manual_seed(0)
    mean_p, mean_q = torch.randn(2, 4, 5, 3, generator=gen, dtype=torch.float64)
    log_std_p, log_std_q = torch.randn(2, 4, 5, 3, generator=gen, dtype=torch.float64)
    ours = diag_gaussian_kl(mean_p, log_std_p, mean_q, log_std_q)
    p = Independent(Normal(mean_p, log_std_p.exp()), 1)
    q = Independent(Normal(mean_q, log_std_q.exp()), 1)
    assert ours.shape == (4, 5)
    torch.testing.assert_close(ours, kl_divergence(p, q), rtol=1e-12, atol=1e-12)
    assert torch.equal(diag_gaussian_kl(mean_p, log_std_p, mean_p, log_std_p), torch.zeros(4, 5))


def test_categorical_kl_matches_torch_distributions() -> None:
    gen = torch.Generator().manual_seed(1)
    logits_p, logits_q = 3 * torch.randn(2, 6, 4, generator=gen, dtype=torch.float64)
    ours = categorical_kl(logits_p, logits_q)
    expected = kl_divergence(Categorical(logits=logits_p), Categorical(logits=logits_q))
    assert ours.shape == (6,)
    torch.testing.assert_close(ours, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(categorical_kl(logits_p, logits_p), torch.zeros(6, dtype=ours.dtype))


def test_categorical_kl_ignores_actions_impossible_under_p() -> None:
    logits_p = torch.tensor([[0.0, -torch.inf, 0.0]])
    logits_q = torch.tensor([[0.0, 0.0, 0.0]])
    # p = (1/2, 0, 1/2), q uniform over 3: KL = log(3/2).
    torch.testing.assert_close(categorical_kl(logits_p, logits_q), torch.tensor([0.405465108]))


def test_l2_penalty_numbers_and_gradients() -> None:
    params = {
        "a": torch.tensor([1.0, 2.0], requires_grad=True),
        "b": torch.tensor([3.0], requires_grad=True),
    }
    anchors = {"a": torch.tensor([0.0, 0.0], requires_grad=True)}
    assert l2_penalty(params, anchors).item() == 5.0  # b has no anchor: not penalised
    weighted = l2_penalty(params, anchors, {"a": torch.tensor([2.0, 1.0])})
    assert weighted.item() == 6.0
    weighted.backward()
    assert params["a"].grad.tolist() == [4.0, 4.0]  # 2 w (θ − θ*)
    assert params["b"].grad is None and anchors["a"].grad is None
    assert l2_penalty(params, {}).item() == 0.0
    with pytest.raises(KeyError, match="c"):
        l2_penalty(params, {"c": torch.zeros(1)})


class _GaussianMLP(nn.Module):
    """3 → 8 (ReLU) → (2 means, 2 log-stds), plus a parameter no output depends on and a frozen
    one."""

    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 4))
        self.unused = nn.Parameter(torch.ones(2))
        self.frozen = nn.Parameter(torch.ones(1), requires_grad=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.body(obs).chunk(2, dim=-1)
        return mean, log_std * self.frozen


def _mlp_params(network: nn.Module, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return network(obs)


def _brute_force_fisher(
    network: nn.Module, observations: torch.Tensor, var_eps: float, clip: bool
) -> dict[str, torch.Tensor]:
    """CW's formula the slow way: autograd of each μ_d and σ_d (the std itself, as CW does),
    one example at a time."""
    named = {n: p for n, p in network.named_parameters() if p.requires_grad}
    total = {n: torch.zeros_like(p) for n, p in named.items()}
    for obs in observations:
        mean, log_std = network(obs.unsqueeze(0))
        std = log_std.exp()
        example = {n: torch.zeros_like(p) for n, p in named.items()}
        for d in range(mean.shape[-1]):
            g_mean = torch.autograd.grad(
                mean[0, d], list(named.values()), retain_graph=True, allow_unused=True
            )
            g_std = torch.autograd.grad(
                std[0, d], list(named.values()), retain_graph=True, allow_unused=True
            )
            for name, gm, gs in zip(named, g_mean, g_std, strict=True):
                gm = torch.zeros_like(named[name]) if gm is None else gm
                gs = torch.zeros_like(named[name]) if gs is None else gs
                var = std[0, d].detach() ** 2
                example[name] += (gm**2 + 2 * gs**2) / (var + var_eps)
        for name in named:
            total[name] += example[name].clamp(min=1e-5) if clip else example[name]
    return {name: value / len(observations) for name, value in total.items()}


@pytest.fixture
def mlp() -> _GaussianMLP:
    torch.manual_seed(0)
    return _GaussianMLP().double()


@pytest.fixture
def states() -> torch.Tensor:
    return torch.randn(20, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)


def test_gaussian_fisher_matches_brute_force(mlp: _GaussianMLP, states: torch.Tensor) -> None:
    # batch_size 7 does not divide 20: the chunking must not change the average.
    fisher = fisher_diagonal(mlp, states, _mlp_params, batch_size=7)
    expected = _brute_force_fisher(mlp, states, var_eps=1e-6, clip=True)
    assert (
        fisher.keys()
        == expected.keys()
        == {
            "body.0.weight",
            "body.0.bias",
            "body.2.weight",
            "body.2.bias",
            "unused",
        }
    )
    for name in expected:
        torch.testing.assert_close(fisher[name], expected[name], rtol=1e-10, atol=1e-14)


def test_the_fisher_s_chunks_shrink_to_its_memory_bound(
    mlp: _GaussianMLP, states: torch.Tensor, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A network too large for ``batch_size`` states at once (a NatureCNN of 18 actions at 256
    needs 30 GB) is done in smaller chunks, with the same result: here one state at a time."""
    expected = _brute_force_fisher(mlp, states, var_eps=1e-6, clip=True)
    monkeypatch.setattr(functional, "FISHER_CHUNK_FLOATS", 1)  # less than one state's
    seen = []
    monkeypatch.setattr(functional, "vmap", lambda f: lambda chunk: seen.append(len(chunk)) or
                        torch.func.vmap(f)(chunk))  # fmt: skip
    fisher = fisher_diagonal(mlp, states, _mlp_params, batch_size=256)
    assert seen == [1] * len(states)
    for name in expected:
        torch.testing.assert_close(fisher[name], expected[name], rtol=1e-10, atol=1e-14)


def test_gaussian_fisher_without_eps_is_the_textbook_formula(
    mlp: _GaussianMLP, states: torch.Tensor
) -> None:
    """Σ_d (∂μ_d)²/σ_d² + 2 (∂ log σ_d)², computed from the jacobians of the whole batch."""
    fisher = fisher_diagonal(mlp, states, _mlp_params, min_value=0.0, var_eps=0.0)
    params = dict(mlp.body.named_parameters())

    def outputs(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.func.functional_call(mlp.body, p, (states,)).chunk(2, dim=-1)

    # (n, A, *shape): output (i, d) depends on state i only, so these are per-state gradients.
    jac_mean, jac_log_std = torch.func.jacrev(outputs)(params)
    _, log_std = mlp(states)
    for name, param in params.items():
        var = log_std.detach().exp().square().view(*log_std.shape, *(1,) * param.dim())
        terms = jac_mean[name].square() / var + 2 * jac_log_std[name].square()
        expected = terms.sum(1).mean(0)
        torch.testing.assert_close(fisher[f"body.{name}"], expected, rtol=1e-10, atol=1e-14)


def test_gaussian_fisher_clips_each_example_from_below(
    mlp: _GaussianMLP, states: torch.Tensor
) -> None:
    fisher = fisher_diagonal(mlp, states, _mlp_params)
    unclipped = _brute_force_fisher(mlp, states, var_eps=1e-6, clip=False)
    # ReLU units that are off for some states give per-example entries under the clip there.
    assert (unclipped["body.0.weight"] < 1e-5).any()
    assert all(bool((value >= 1e-5).all()) for value in fisher.values())
    assert torch.equal(fisher["unused"], torch.full((2,), 1e-5, dtype=torch.float64))
    assert "frozen" not in fisher


def test_gaussian_fisher_restricted_to_names(mlp: _GaussianMLP, states: torch.Tensor) -> None:
    some = fisher_diagonal(mlp, states, _mlp_params, names={"body.2.bias", "frozen"})
    full = fisher_diagonal(mlp, states, _mlp_params)
    assert some.keys() == {"body.2.bias"}  # frozen: does not require grad
    # No graph into the parameters left out, which the outputs also depend on.
    assert not some["body.2.bias"].requires_grad
    assert fisher_diagonal(mlp, states, _mlp_params, names={"frozen"}) == {}
    with pytest.raises(KeyError, match="typo"):
        fisher_diagonal(mlp, states, _mlp_params, names={"typo"})
    torch.testing.assert_close(some["body.2.bias"], full["body.2.bias"], rtol=1e-12, atol=0)


def _box(n: int) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (n,))


def test_sb3_gaussian_params_of_a_sac_actor() -> None:
    actor = Actor(_box(3), _box(2), [16, 16], FlattenExtractor(_box(3)), 3)
    obs = torch.randn(5, 3)
    mean, log_std = sb3_gaussian_params(actor, obs)
    expected_mean, expected_log_std, _ = actor.get_action_dist_params(obs)
    assert mean.shape == log_std.shape == (5, 2)
    assert torch.equal(mean, expected_mean) and torch.equal(log_std, expected_log_std)
    sde_actor = Actor(_box(3), _box(2), [16], FlattenExtractor(_box(3)), 3, use_sde=True)
    with pytest.raises(ValueError, match="gSDE"):
        sb3_gaussian_params(sde_actor, obs)


def test_kl_dispatches_on_the_kind_of_distribution() -> None:
    gen = torch.Generator().manual_seed(5)
    mean, log_std, logits = torch.randn(3, 4, 2, generator=gen)
    gaussian = GaussianParams(mean, log_std)
    torch.testing.assert_close(
        kl(gaussian, (mean + 1, log_std)), diag_gaussian_kl(mean, log_std, mean + 1, log_std)
    )  # a plain (mean, log_std) pair is a Gaussian
    torch.testing.assert_close(
        kl(CategoricalParams(logits), CategoricalParams(2 * logits)),
        categorical_kl(logits, 2 * logits),
    )
    with pytest.raises(TypeError, match="GaussianParams but q is CategoricalParams"):
        kl(gaussian, CategoricalParams(logits))


class _CategoricalMLP(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 4))

    def forward(self, obs: torch.Tensor) -> CategoricalParams:
        return CategoricalParams(self.body(obs))


def test_categorical_fisher_matches_brute_force(states: torch.Tensor) -> None:
    # F(s) = Σ_a π(a|s) (∂ log π(a|s)/∂θ)², clipped per example at 1e-5, averaged.
    torch.manual_seed(0)
    network = _CategoricalMLP().double()
    fisher = fisher_diagonal(network, states, lambda net, obs: net(obs), batch_size=7)
    named = dict(network.named_parameters())
    expected = {name: torch.zeros_like(p) for name, p in named.items()}
    for obs in states:
        log_prob = torch.log_softmax(network(obs.unsqueeze(0)).logits[0], dim=-1)
        example = {name: torch.zeros_like(p) for name, p in named.items()}
        for a in range(4):
            grads = torch.autograd.grad(log_prob[a], list(named.values()), retain_graph=True)
            for name, grad in zip(named, grads, strict=True):
                example[name] += log_prob[a].exp().detach() * grad.square()
        for name in named:
            expected[name] += example[name].clamp(min=1e-5) / len(states)
    assert fisher.keys() == expected.keys()
    for name in expected:
        torch.testing.assert_close(fisher[name], expected[name], rtol=1e-10, atol=1e-14)


def _ppo_policy(action_space: spaces.Space):
    from stable_baselines3.common.policies import ActorCriticPolicy

    torch.manual_seed(0)
    return ActorCriticPolicy(_box(3), action_space, lambda _: 1e-3, net_arch=[8])


@pytest.mark.parametrize("action_space", [_box(2), spaces.Discrete(3)], ids=["box", "discrete"])
def test_sb3_policy_path_is_the_distribution_sb3_builds(action_space: spaces.Space) -> None:
    policy = _ppo_policy(action_space)
    obs = torch.randn(6, 3)
    params = sb3_dist_params(SB3PolicyPath(policy), obs)
    dist = policy.get_distribution(obs).distribution
    if isinstance(action_space, spaces.Box):
        assert isinstance(params, GaussianParams)
        torch.testing.assert_close(params.mean, dist.mean, rtol=0, atol=0)
        torch.testing.assert_close(params.log_std.exp(), dist.stddev)
        assert params.log_std.shape == (6, 2)
    else:
        assert isinstance(params, CategoricalParams)
        torch.testing.assert_close(torch.log_softmax(params.logits, -1), dist.logits)
    with pytest.raises(TypeError, match="SB3PolicyPath"):
        sb3_gaussian_params(policy, obs)  # the whole ActorCriticPolicy is not a network of ours


def test_sb3_policy_path_refuses_gsde() -> None:
    from stable_baselines3.common.policies import ActorCriticPolicy

    policy = ActorCriticPolicy(_box(3), _box(2), lambda _: 1e-3, net_arch=[8], use_sde=True)
    with pytest.raises(ValueError, match="StateDependentNoiseDistribution"):
        SB3PolicyPath(policy)
