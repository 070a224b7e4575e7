"""Agents with their regulariser state round-trip through SB3's save/load, in safe formats; a
saved agent loads by itself, from whatever SB3's load takes, with SB3's errors (SB3's own tests
on our agents: ``.ci/sb3-conformance``); and zips go both ways between our agents and upstream
SB3's."""

from __future__ import annotations

import copy
import errno
import io
import json
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC

from forgetting_bench import registry
from forgetting_bench.agents.ppo import RegularisedPPO
from forgetting_bench.agents.regularised import LEGACY_STATE_MEMBER, STATE_MEMBER
from forgetting_bench.agents.sac import RegularisedSAC
from forgetting_bench.agents.training_state import load_training_state, save_training_state
from forgetting_bench.errors import CheckpointError, CheckpointNotFoundError
from forgetting_bench.regularisers import EWC, L2, BehaviouralCloning, KLToPrior
from forgetting_bench.regularisers.base import PretrainData, shared_parameters

KWARGS = dict(
    learning_starts=50, batch_size=16, buffer_size=500, policy_kwargs=dict(net_arch=[16]),
    seed=0, device="cpu",
)  # fmt: skip


def _regularisers() -> list:
    return [
        L2(2.0),
        EWC(100.0, n_states=64),
        BehaviouralCloning(1.0, memory_size=32),
        KLToPrior(0.5, decay=0.9),
    ]


def _penalties(model: RegularisedSAC, obs: torch.Tensor) -> list[float]:
    return [reg.penalty(model.actor, obs).item() for reg in model.regularisers]


@pytest.fixture
def finetuned(tmp_path: Path) -> tuple[RegularisedSAC, Path]:
    model = RegularisedSAC("MlpPolicy", "Pendulum-v1", regularisers=_regularisers(), **KWARGS)
    model.learn(60)
    model.start_finetuning(PretrainData(torch.randn(100, 3)))
    model.learn(40, reset_num_timesteps=False)
    path = tmp_path / "agent.zip"
    model.save(path)
    return model, path


def test_regulariser_state_round_trips(finetuned: tuple[RegularisedSAC, Path]) -> None:
    model, path = finetuned
    with zipfile.ZipFile(path) as archive:
        assert "regulariser_state.pt" in archive.namelist()
    loaded = RegularisedSAC.load(path, env=gym.make("Pendulum-v1"), regularisers=_regularisers())
    assert loaded.finetuning and loaded.regulariser_names == ["l2", "ewc", "bc", "kl"]
    for a, b in zip(
        model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    ewc, ewc_loaded = model.regularisers[1], loaded.regularisers[1]
    for name, fisher in ewc.fisher.items():
        assert torch.equal(fisher, ewc_loaded.fisher[name])
    obs = torch.randn(8, 3)
    assert _penalties(loaded, obs) == pytest.approx(_penalties(model, obs), rel=1e-6)
    # The penalties are real: non-zero after the fine-tuning steps.
    assert all(p > 0 for p in _penalties(loaded, obs)[:2])
    loaded.learn(20, reset_num_timesteps=False)  # and it trains on


def test_a_saved_agent_loads_by_itself(finetuned: tuple[RegularisedSAC, Path]) -> None:
    # SB3's contract: the zip is self-contained. The regularisers are built again from the
    # registry with the arguments they were built with, and take their saved state.
    model, path = finetuned
    loaded = RegularisedSAC.load(path, env=gym.make("Pendulum-v1"))
    assert loaded.finetuning and [type(r) for r in loaded.regularisers] == [
        L2,
        EWC,
        BehaviouralCloning,
        KLToPrior,
    ]
    assert [r.arguments for r in loaded.regularisers] == [r.arguments for r in model.regularisers]
    assert loaded.regularisers[0].coef == 2.0 and loaded.regularisers[1].n_states == 64
    assert loaded.regularisers[3].decay == 0.9 and loaded.regularisers[3].env_steps == 40
    obs = torch.randn(8, 3)
    assert _penalties(loaded, obs) == pytest.approx(_penalties(model, obs), rel=1e-6)
    assert all(p > 0 for p in _penalties(loaded, obs)[:2])
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.logger.name_to_value["reg/l2"] > 0


def test_a_checkpoint_resumes_by_itself(finetuned, tmp_path: Path) -> None:
    model, _ = finetuned
    save_training_state(model, tmp_path)
    resumed = load_training_state(RegularisedSAC, tmp_path, gym.make("Pendulum-v1"))
    assert resumed.regulariser_names == ["l2", "ewc", "bc", "kl"]
    obs = torch.randn(8, 3)
    assert _penalties(resumed, obs) == pytest.approx(_penalties(model, obs), rel=1e-6)


def test_given_regularisers_must_match_unless_lenient(finetuned) -> None:
    model, path = finetuned
    env = gym.make("Pendulum-v1")
    with pytest.raises(
        CheckpointError, match=r"saved with regularisers \['l2', 'ewc', 'bc', 'kl'\]"
    ):
        RegularisedSAC.load(path, env=env, regularisers=[L2()])
    with pytest.raises(CheckpointError, match="loaded with \\[\\]"):
        RegularisedSAC.load(path, env=env, regularisers=[])
    # strict=False takes what fits: each given one the state of the saved one of its kind.
    kl, l2 = KLToPrior(0.5, decay=0.9), L2(2.0)
    lenient = RegularisedSAC.load(path, env=env, regularisers=[kl, l2], strict=False)
    obs = torch.randn(8, 3)
    saved = dict(zip(model.regulariser_names, _penalties(model, obs), strict=True))
    assert _penalties(lenient, obs) == pytest.approx([saved["kl"], saved["l2"]], rel=1e-6)
    assert kl.env_steps == 40
    assert not RegularisedSAC.load(path, env=env, regularisers=[], strict=False).regularisers


def _trunk(network: torch.nn.Module) -> dict[str, torch.nn.Parameter]:
    return {k: v for k, v in shared_parameters(network).items() if not k.startswith("mu.")}


class HalfL2(L2):
    """A plugin's regulariser (this module plays the plugin): L2 under another name."""

    name = "half-l2"


def _plain_sac(regularisers: list) -> RegularisedSAC:
    model = RegularisedSAC("MlpPolicy", "Pendulum-v1", regularisers=regularisers, **KWARGS)
    model.start_finetuning()
    with torch.no_grad():
        for param in model.actor.parameters():
            param.add_(0.1)
    return model


def test_what_a_zip_cannot_build_is_named_in_one_line(tmp_path: Path, monkeypatch) -> None:
    obs = torch.randn(8, 3)
    # Code (a parameter selector) is not data: the zip says so, and given, it loads.
    _plain_sac([L2(1.0, parameters=_trunk)]).save(tmp_path / "code.zip")
    with pytest.raises(
        CheckpointError,
        match=r"^regulariser 0 \(.*l2:L2\) was built with code "
        r"for parameters, which a zip cannot hold: pass regularisers=\[\.\.\.\]$",
    ):
        RegularisedSAC.load(tmp_path / "code.zip")
    given = RegularisedSAC.load(tmp_path / "code.zip", regularisers=[L2(1.0, parameters=_trunk)])
    assert given.regularisers[0].penalty(given.actor, obs) > 0

    # An unregistered class cannot be built again either.
    _plain_sac([HalfL2(0.5)]).save(tmp_path / "unregistered.zip")
    with pytest.raises(CheckpointError, match=r"^regulariser 0 \(.*:HalfL2\) was not registered "
                       r"when the agent was saved"):  # fmt: skip
        RegularisedSAC.load(tmp_path / "unregistered.zip")

    # A plugin's regulariser builds again while its plugin is registered, and only then.
    shipped = registry.regularisers
    monkeypatch.setattr(registry, "regularisers", copy.deepcopy(shipped))
    registry.regularisers.register("half-l2", HalfL2)
    model = _plain_sac([HalfL2(0.5)])
    model.save(tmp_path / "plugin.zip")
    loaded = RegularisedSAC.load(tmp_path / "plugin.zip")
    assert type(loaded.regularisers[0]) is HalfL2 and loaded.regularisers[0].coef == 0.5
    reg, reg_loaded = model.regularisers[0], loaded.regularisers[0]
    assert reg_loaded.penalty(loaded.actor, obs).item() == pytest.approx(
        reg.penalty(model.actor, obs).item(), rel=1e-6
    )
    monkeypatch.setattr(registry, "regularisers", shipped)
    with pytest.raises(CheckpointError, match=r"regulariser 'half-l2' \(.*:HalfL2\), which is not "
                       r"registered: import its plugin") as unknown:  # fmt: skip
        RegularisedSAC.load(tmp_path / "plugin.zip")
    assert "\n" not in str(unknown.value)

    # A zip of before the regularisers were recorded names them and asks for them.
    old = tmp_path / "old.zip"
    with zipfile.ZipFile(tmp_path / "plugin.zip") as archive, zipfile.ZipFile(old, "w") as copy_:
        for info in archive.infolist():
            content = archive.read(info)
            if info.filename == "data":
                data = json.loads(content)
                del data["regulariser_specs"]
                content = json.dumps(data).encode()
            copy_.writestr(info, content)
    with pytest.raises(CheckpointError, match=r"saved with regularisers \['half-l2'\] before zips "
                       r"recorded how to build them"):  # fmt: skip
        RegularisedSAC.load(old)


def _same_penalties(a: RegularisedPPO, b: RegularisedPPO, obs: torch.Tensor) -> None:
    assert [r.name for r in a.regularisers] == [r.name for r in b.regularisers]
    for reg_a, reg_b in zip(a.regularisers, b.regularisers, strict=True):
        assert reg_a.penalty(a.network_for(reg_a), obs).item() == pytest.approx(
            reg_b.penalty(b.network_for(reg_b), obs).item(), rel=1e-6
        )


@pytest.mark.parametrize("regularised", [False, True], ids=["plain", "l2"])
def test_save_and_load_take_what_sb3s_take(tmp_path: Path, regularised: bool) -> None:
    # Paths (str, pathlib.Path, with or without .zip) and file objects (io.BufferedIOBase:
    # BytesIO, a file open for reading, SB3's own test's TemporaryFile read back unrewound).
    model = RegularisedPPO(
        "MlpPolicy", "CartPole-v1", regularisers=[L2(1.0)] if regularised else [], n_steps=32,
        batch_size=16, policy_kwargs=dict(net_arch=[8]), seed=0, device="cpu",
    )  # fmt: skip
    model.start_finetuning()
    model.learn(64)
    obs = torch.randn(4, 4)
    model.save(str(tmp_path / "str"))
    model.save(tmp_path / "path.zip")
    for path in (str(tmp_path / "str"), tmp_path / "str.zip", tmp_path / "path"):
        _same_penalties(RegularisedPPO.load(path), model, obs)
    with open(tmp_path / "path.zip", "rb") as file:
        _same_penalties(RegularisedPPO.load(file), model, obs)
        assert not file.closed
    buffer = io.BytesIO()
    model.save(buffer)
    _same_penalties(RegularisedPPO.load(io.BytesIO(buffer.getvalue())), model, obs)
    with tempfile.TemporaryFile() as file:
        model.save(file)
        loaded = RegularisedPPO.load(file)
        assert not file.closed
    _same_penalties(loaded, model, obs)
    _same_weights(loaded, model)
    with pytest.raises(TypeError):  # as SB3's
        RegularisedPPO.load(123)


def test_errors_carry_sb3s_text(tmp_path: Path) -> None:
    bad = tmp_path / "not_a_zip.zip"
    bad.write_text("this is not a zip file")
    with pytest.raises(ValueError) as upstream:
        PPO.load(str(bad))
    for source in (str(bad), bad):
        with pytest.raises(ValueError, match="wasn't a zip-file") as ours:
            RegularisedPPO.load(source)
        assert isinstance(ours.value, CheckpointError)
        assert str(ours.value) == f"cannot load RegularisedPPO from '{bad}': {upstream.value}"
    with open(bad, "rb") as file, pytest.raises(CheckpointError, match="wasn't a zip-file"):
        RegularisedPPO.load(file)
    with pytest.raises(FileNotFoundError) as upstream_missing:
        PPO.load(tmp_path / "absent")
    with pytest.raises(CheckpointNotFoundError, match="no saved agent at") as missing:
        RegularisedPPO.load(tmp_path / "absent")
    absent = tmp_path / "absent"
    assert str(missing.value) == (
        f"[Errno 2] no saved agent at '{absent}': No such file or directory: '{absent}.zip'"
    )
    assert (missing.value.errno, missing.value.filename) == (
        errno.ENOENT,
        upstream_missing.value.filename,
    )


def test_missing_and_corrupt_files_give_one_clear_error(tmp_path: Path, finetuned) -> None:
    # Each is a CheckpointError and also what SB3 raises (FileNotFoundError, ValueError).
    with pytest.raises(CheckpointNotFoundError, match="no saved agent at") as missing:
        RegularisedSAC.load(tmp_path / "absent.zip")
    assert isinstance(missing.value, FileNotFoundError) and isinstance(
        missing.value, CheckpointError
    )
    corrupt = tmp_path / "corrupt.zip"
    corrupt.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match=r"cannot load RegularisedSAC from .*wasn't a zip") as bad:
        RegularisedSAC.load(corrupt)
    assert isinstance(bad.value, CheckpointError)
    _, path = finetuned
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(CheckpointError):
        RegularisedSAC.load(truncated, regularisers=_regularisers())
    with pytest.raises(CheckpointError, match="a directory, not a saved agent") as directory:
        RegularisedSAC.load(tmp_path)
    assert not isinstance(directory.value, OSError) and "\n" not in str(directory.value)


def test_a_missing_checkpoint_file_is_a_file_not_found_error(finetuned, tmp_path: Path) -> None:
    model, _ = finetuned
    save_training_state(model, tmp_path)
    (tmp_path / "replay_buffer.pkl").unlink()
    with pytest.raises(CheckpointNotFoundError, match=r"replay_buffer\.pkl") as error:
        load_training_state(RegularisedSAC, tmp_path, gym.make("Pendulum-v1"), _regularisers())
    assert isinstance(error.value, FileNotFoundError)


def _edit_state(
    path: Path, out: Path, edit: Callable[[dict], None], member: str = STATE_MEMBER
) -> None:
    """Copy the zip at ``path`` to ``out`` with its regulariser state passed through ``edit``
    and stored as ``member``."""
    with zipfile.ZipFile(path) as archive, zipfile.ZipFile(out, "w") as copy:
        for info in archive.infolist():
            if info.filename != STATE_MEMBER:
                copy.writestr(info, archive.read(info))
        state = torch.load(io.BytesIO(archive.read(STATE_MEMBER)), weights_only=True)
        edit(state)
        buffer = io.BytesIO()
        torch.save(state, buffer)
        copy.writestr(member, buffer.getvalue())


def test_a_partial_or_foreign_regulariser_state_is_refused(finetuned, tmp_path: Path) -> None:
    model, path = finetuned
    env = gym.make("Pendulum-v1")
    partial = tmp_path / "partial.zip"
    _edit_state(path, partial, lambda state: state.pop("0.l2.anchor.mu.bias"))
    with pytest.raises(CheckpointError, match=r"missing key\(s\) '0\.l2\.anchor\.mu\.bias'"):
        RegularisedSAC.load(partial, env=env, regularisers=_regularisers())
    # Lenient: loads what fits (mu.bias is no longer protected).
    lenient = RegularisedSAC.load(partial, env=env, regularisers=_regularisers(), strict=False)
    obs = torch.randn(8, 3)
    l2, l2_lenient = model.regularisers[0], lenient.regularisers[0]
    assert 0 < l2_lenient.penalty(lenient.actor, obs) < l2.penalty(model.actor, obs)
    foreign = tmp_path / "foreign.zip"
    _edit_state(path, foreign, lambda state: state.update({"4.ewc.fisher.x": torch.ones(1)}))
    with pytest.raises(CheckpointError, match=r"unexpected key\(s\) '4\.ewc\.fisher\.x'"):
        RegularisedSAC.load(foreign, env=env, regularisers=_regularisers())
    RegularisedSAC.load(foreign, env=env, regularisers=_regularisers(), strict=False)


def test_a_zip_of_the_legacy_layout_loads(finetuned, tmp_path: Path) -> None:
    # Before regulariser_state.pt, the state was an SB3 .pth member, which SB3 cannot load.
    model, path = finetuned
    legacy = tmp_path / "legacy.zip"
    _edit_state(path, legacy, lambda state: None, member=LEGACY_STATE_MEMBER)
    loaded = RegularisedSAC.load(legacy, env=gym.make("Pendulum-v1"), regularisers=_regularisers())
    obs = torch.randn(8, 3)
    assert _penalties(loaded, obs) == pytest.approx(_penalties(model, obs), rel=1e-6)


SAC_KWARGS = {k: v for k, v in KWARGS.items() if k != "seed"}


def _same_weights(a, b) -> None:
    mine, theirs = a.policy.state_dict(), b.policy.state_dict()
    assert mine.keys() == theirs.keys()
    for name in mine:
        assert torch.equal(mine[name], theirs[name]), name


def test_an_upstream_sac_zip_fine_tunes_with_regularisers(tmp_path: Path) -> None:
    # A plain SB3 agent (a user's own, an RL Zoo one) is a pre-trained model like ours.
    upstream = SAC("MlpPolicy", "Pendulum-v1", seed=0, **SAC_KWARGS)
    upstream.learn(100)
    upstream.save(tmp_path / "upstream")
    env = gym.make("Pendulum-v1")
    model = RegularisedSAC.load(tmp_path / "upstream", env=env, regularisers=_regularisers())
    _same_weights(model, upstream)
    assert not model.finetuning and model.regulariser_names == ["l2", "ewc", "bc", "kl"]
    states = torch.as_tensor(upstream.replay_buffer.observations[:100, 0])
    model.start_finetuning(PretrainData(states))
    assert all(abs(p) < 1e-6 for p in _penalties(model, states))
    model.learn(300, reset_num_timesteps=False)
    logged = model.logger.name_to_value
    assert all(logged[f"reg/{name}"] > 0 for name in ("l2", "ewc", "bc", "kl"))
    assert all(p > 0 for p in _penalties(model, states))


def test_an_upstream_ppo_zip_fine_tunes_with_regularisers(tmp_path: Path) -> None:
    ppo_kwargs = dict(n_steps=64, batch_size=32, n_epochs=2, policy_kwargs=dict(net_arch=[16]))
    upstream = PPO("MlpPolicy", "CartPole-v1", seed=0, device="cpu", **ppo_kwargs)
    upstream.learn(64)
    upstream.save(tmp_path / "upstream")
    regs = [L2(1.0), EWC(100.0, n_states=64), BehaviouralCloning(memory_size=64), KLToPrior()]
    model = RegularisedPPO.load(
        tmp_path / "upstream", env=gym.make("CartPole-v1"), regularisers=regs
    )
    _same_weights(model, upstream)
    model.start_finetuning(PretrainData(torch.randn(64, 4)))
    model.learn(128, reset_num_timesteps=False)
    assert all(model.logger.name_to_value[f"reg/{reg.name}"] > 0 for reg in regs)


def test_our_zips_load_in_upstream_sb3(finetuned, tmp_path: Path) -> None:
    # Without regularisers our zip is upstream's: the same objects, loadable by SAC.load.
    plain = RegularisedSAC("MlpPolicy", "Pendulum-v1", **KWARGS)
    upstream = SAC("MlpPolicy", "Pendulum-v1", **KWARGS)
    assert plain.get_parameters().keys() == upstream.get_parameters().keys()
    plain.learn(60)
    plain.save(tmp_path / "plain.zip")
    with zipfile.ZipFile(tmp_path / "plain.zip") as archive:
        assert STATE_MEMBER not in archive.namelist()
    _same_weights(SAC.load(tmp_path / "plain.zip"), plain)
    # With regularisers too: upstream ignores their state.
    model, path = finetuned
    _same_weights(SAC.load(path, env=gym.make("Pendulum-v1")), model)
    ppo = RegularisedPPO(
        "MlpPolicy", "CartPole-v1", n_steps=32, batch_size=16, seed=0, device="cpu"
    )
    assert ppo.get_parameters().keys() == {"policy", "policy.optimizer"}
    ppo.save(tmp_path / "ppo.zip")
    loaded = PPO.load(tmp_path / "ppo.zip")
    _same_weights(loaded, ppo)
    np.testing.assert_equal(
        loaded.predict(np.zeros(4), deterministic=True)[0],
        ppo.predict(np.zeros(4), deterministic=True)[0],
    )


def test_ppo_round_trips_its_regulariser_state(tmp_path: Path) -> None:
    model = RegularisedPPO(
        "MlpPolicy", "CartPole-v1", regularisers=[L2(1.0)], n_steps=32, batch_size=16,
        policy_kwargs=dict(net_arch=[8]), seed=0, device="cpu",
    )  # fmt: skip
    model.start_finetuning()
    model.learn(64)
    model.save(tmp_path / "ppo")
    loaded = RegularisedPPO.load(tmp_path / "ppo", regularisers=[L2(1.0)])
    obs = torch.randn(4, 4)
    (reg,), (reg_loaded,) = model.regularisers, loaded.regularisers
    assert reg_loaded.penalty(loaded.network_for(reg_loaded), obs).item() == pytest.approx(
        reg.penalty(model.network_for(reg), obs).item()
    )
