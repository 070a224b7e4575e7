"""What RegularisedSAC and RegularisedPPO share: the regulariser list, the phase boundary, and
saving the regularisers' retained state inside SB3's zip in a tensor-only format.

Saving: ``model.save(path)`` writes SB3's zip as upstream writes it, plus (only when the agent
has regularisers) one more member, ``regulariser_state.pt``: every regulariser's
``state_dict``, read back with ``torch.load(weights_only=True)``. The regulariser names and the
fine-tuning flag go into SB3's JSON data. SB3 reads a zip's ``.pth`` members as state dicts of
its own objects and ignores the others, so upstream ``SAC.load``/``PPO.load`` load our zips,
with or without regularisers (they ignore the regulariser state), and ``get_parameters()`` holds
upstream's objects only.

Loading: regularisers hold configuration (coefficients, selectors) that is code, not data, so
they are built again and passed in — ``RegularisedSAC.load(path, env, regularisers=[EWC(),
...])`` — and the saved state is loaded into them, strictly by default: kinds that differ from
the saved ones, and missing or unexpected state keys, raise a
:class:`~forgetting_bench.errors.CheckpointError`. A zip without regulariser state (upstream
SB3's, an RL Zoo agent, ours saved without regularisers before fine-tuning) loads with any
regularisers, not yet started: call ``start_finetuning``.
"""

from __future__ import annotations

import io
import pathlib
import zipfile
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.save_util import open_path
from torch import nn

from forgetting_bench.errors import CheckpointError, CheckpointNotFoundError, IncompatibleStateError
from forgetting_bench.regularisers.base import NotStartedError, PretrainData, Regulariser

STATE_MEMBER = "regulariser_state.pt"
"""The zip member of the regularisers' state; not ``.pth``, so that upstream SB3 ignores it."""
LEGACY_STATE_MEMBER = "regulariser_state.pth"
"""Where zips written before ``STATE_MEMBER`` kept it (SB3 cannot load those)."""


class RegulariserState:
    """All regularisers' tensors as one object with ``state_dict``/``load_state_dict``, as a
    network's (keys ``<index>.<name>.<key>``)."""

    def __init__(self, agent: RegularisedAlgorithm) -> None:
        self._agent = agent

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            f"{i}.{reg.name}.{key}": value
            for i, reg in enumerate(self._agent.regularisers)
            for key, value in reg.state_dict().items()
        }

    def load_state_dict(self, state: Mapping[str, torch.Tensor], strict: bool = True) -> None:
        """Each regulariser's part of ``state``; ``strict``: keys of no regulariser, and the
        regularisers' own missing or unexpected keys, raise
        :class:`~forgetting_bench.errors.IncompatibleStateError` naming them."""
        regs = self._agent.regularisers
        prefixes = [f"{i}.{reg.name}." for i, reg in enumerate(regs)]
        stray = [key for key in state if not key.startswith(tuple(prefixes))]
        if strict and stray:
            raise IncompatibleStateError("the regularisers", [], stray)
        for prefix, reg in zip(prefixes, regs, strict=True):
            part = {k.removeprefix(prefix): v for k, v in state.items() if k.startswith(prefix)}
            try:
                reg.load_state_dict(part, strict=strict)
            except IncompatibleStateError as error:
                raise error.with_prefix(prefix, "the regularisers") from None


class RegularisedAlgorithm(BaseAlgorithm):
    """Mixin for an SB3 algorithm: ``class RegularisedSAC(RegularisedAlgorithm, SAC)``."""

    def __init__(self, *args: Any, regularisers: Sequence[Regulariser] = (), **kwargs: Any) -> None:
        self.regularisers = list(regularisers)
        self.regulariser_names = [reg.name for reg in self.regularisers]
        """The regularisers' names as of the last save or load (saved in SB3's data)."""
        self.regulariser_state = RegulariserState(self)
        self.finetuning = False
        super().__init__(*args, **kwargs)

    def network_for(self, reg: Regulariser) -> nn.Module:
        """The network ``reg`` protects."""
        raise NotImplementedError

    def start_finetuning(self, data: PretrainData | None = None) -> None:
        """Fine-tuning begins from the current (pre-trained) networks: start every regulariser."""
        for reg in self.regularisers:
            reg.start(self.network_for(reg), data)
        self.finetuning = True
        self._timesteps_seen = self.num_timesteps

    def _advance_regularisers(self) -> None:
        """Before an update: tell the regularisers the environment steps collected since the
        last one (all of them when a ``learn(reset_num_timesteps=True)`` restarted the count;
        the count is saved with the agent, so a resumed run goes on where it stopped)."""
        if not self.finetuning:
            return
        seen = getattr(self, "_timesteps_seen", 0)
        steps = self.num_timesteps - seen if self.num_timesteps >= seen else self.num_timesteps
        self._timesteps_seen = self.num_timesteps
        if steps > 0:
            for reg in self.regularisers:
                reg.advance(steps)

    def end_finetuning(self) -> None:
        for reg in self.regularisers:
            reg.end()
        self.finetuning = False

    def _entropy_replaced(self) -> bool:
        """Whether the entropy terms are off now: fine-tuning with an actor regulariser that
        ``replaces_entropy`` (VPT-style KL to the prior)."""
        return self.finetuning and any(
            reg.replaces_entropy and reg.target == "actor" for reg in self.regularisers
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "regularisers", "regulariser_state"]

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Sequence[str] | None = None,
        include: Sequence[str] | None = None,
    ) -> None:
        """SB3's ``save``, with the regularisers' state as the member ``regulariser_state.pt``
        (only when there are regularisers)."""
        self.regulariser_names = [reg.name for reg in self.regularisers]
        archive = io.BytesIO()
        super().save(archive, exclude, include)
        if self.regularisers:
            with (
                zipfile.ZipFile(archive, "a") as zipped,
                zipped.open(STATE_MEMBER, "w", force_zip64=True) as member,
            ):
                torch.save(self.regulariser_state.state_dict(), member)
        file = open_path(path, "w", verbose=0, suffix="zip")
        file.write(archive.getvalue())
        if isinstance(path, str | pathlib.Path):
            file.close()

    @classmethod
    def load(  # type: ignore[override]
        cls,
        path: str | pathlib.Path | io.BufferedIOBase,
        env: Any = None,
        device: torch.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        *,
        regularisers: Sequence[Regulariser] = (),
        strict: bool = True,
        **kwargs: Any,
    ) -> Any:
        """SB3's ``load`` (same arguments), which also restores the regularisers' state.

        Args:
            regularisers: built again as they were saved (same kinds, same order); from a zip
                without regulariser state (upstream SB3's, or ours before fine-tuning) any list
                loads, not yet started.
            strict: refuse missing or unexpected regulariser state keys (as torch's
                ``load_state_dict``); ``False`` loads what fits (see each regulariser).

        Raises:
            CheckpointNotFoundError: no file at ``path`` (nor at ``path.zip``); also a
                ``FileNotFoundError``.
            CheckpointError: ``path`` is a directory, the file is not a whole saved agent, or it
                does not match ``env`` or ``regularisers``; also a ``ValueError``.
        """
        raw = _read(cls.__name__, path)
        try:
            sb3_zip, member = _split_state(raw)
            model = super().load(
                io.BytesIO(sb3_zip), env, device, custom_objects, print_system_info, force_reset,
                **kwargs,
            )  # fmt: skip
            state = None
            if member is not None:
                state = torch.load(io.BytesIO(member), map_location=model.device, weights_only=True)
            model._restore_regularisers(list(regularisers), state, strict)
        except CheckpointError:
            raise
        except (zipfile.BadZipFile, EOFError, KeyError, RuntimeError, ValueError) as error:
            raise CheckpointError(
                f"cannot load {cls.__name__} from {_name(path)}: {type(error).__name__}: {error}"
            ) from None
        return model

    def _restore_regularisers(
        self,
        regularisers: list[Regulariser],
        state: Mapping[str, torch.Tensor] | None,
        strict: bool,
    ) -> None:
        """Install ``regularisers`` with the saved ``state`` (None: the zip had none)."""
        saved, given = self.regulariser_names, [reg.name for reg in regularisers]
        self.regularisers, self.regulariser_names = regularisers, given
        if state is None and not saved and not self.finetuning:
            return  # a pre-trained agent: the regularisers start with start_finetuning
        if saved != given:
            raise CheckpointError(
                f"the agent was saved with regularisers {saved} but is loaded with {given}; "
                "pass regularisers=[...] of the same kinds, in the same order"
            )
        self.regulariser_state.load_state_dict(state or {}, strict=strict)
        if not strict:
            return
        for i, reg in enumerate(regularisers):
            if not (self.finetuning or reg.state_dict()):
                continue
            try:
                reg.verify(self.network_for(reg))
            except IncompatibleStateError as error:
                raise error.with_prefix(f"{i}.{reg.name}.", "the regularisers") from None
            except NotStartedError:
                raise CheckpointError(
                    f"regulariser {i} ({reg.name}) has no saved state, but the agent was saved "
                    "while fine-tuning"
                ) from None


def _name(path: Any) -> str:
    return repr(str(path)) if isinstance(path, str | pathlib.Path) else type(path).__name__


def _read(cls_name: str, path: str | pathlib.Path | io.BufferedIOBase) -> bytes:
    """The bytes of the saved agent at ``path`` (or ``path.zip``, as SB3 looks), or a file-like
    object's."""
    if not isinstance(path, str | pathlib.Path):
        return path.read()
    for candidate in (pathlib.Path(path), pathlib.Path(f"{path}.zip")):
        if candidate.is_file():
            return candidate.read_bytes()
    if pathlib.Path(path).is_dir():
        raise CheckpointError(
            f"cannot load {cls_name} from {str(path)!r}: a directory, not a saved agent (a .zip "
            "file); a training checkpoint directory loads with load_training_state"
        )
    raise CheckpointNotFoundError(f"no saved agent at {str(path)!r}")


def _split_state(raw: bytes) -> tuple[bytes, bytes | None]:
    """SB3's zip and our regulariser state member (None if there is none) of ``raw``. A zip of
    the legacy layout, which SB3 cannot load, is rewritten without its state member."""
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        names = archive.namelist()
        if "data" not in names:
            raise ValueError("a zip, but not a saved SB3 agent (it has no 'data' member)")
        if STATE_MEMBER in names:
            return raw, archive.read(STATE_MEMBER)
        if LEGACY_STATE_MEMBER not in names:
            return raw, None
        rewritten = io.BytesIO()
        with zipfile.ZipFile(rewritten, "w") as out:
            for info in archive.infolist():
                if info.filename != LEGACY_STATE_MEMBER:
                    out.writestr(info, archive.read(info))
        return rewritten.getvalue(), archive.read(LEGACY_STATE_MEMBER)
