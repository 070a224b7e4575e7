"""The NetHack policy's encoder: the map, the crop around the agent and the status (NLE's
baseline's three inputs, Küttler et al. 2020, made of the terminal: :mod:`.observation`), at a
CPU's size.

Each cell of the map and of the crops is embedded (its character, 256 values, in 16
dimensions; its colour, 32 values, in 4) and read by two 3 × 3 convolutions, with stride 2 on
the map (with the trail as a 21st channel) and stride 1 on the crop (the current and the
previous step's cells as one image of twice the channels); the status is scaled
(:data:`STATUS_SCALE`; gold and time by log(1 + x)) and read by a layer of 32. The three are
concatenated and mapped to ``features_dim`` (ELU throughout). SB3 policies take it as
``features_extractor_class`` (:meth:`policy_kwargs`).
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from forgetting_bench.testbeds.nethack.observation import COLUMNS, CROP, LAYOUT, ROWS, STATUS

STATUS_SCALE = {"strength": 25, "dexterity": 25, "constitution": 25, "intelligence": 25,
                "wisdom": 25, "charisma": 25, "depth": 10, "gold": 10, "hit_points": 50,
                "max_hit_points": 50, "energy": 50, "max_energy": 50, "armour_class": 10,
                "experience_level": 10, "time": 10, "hungry": 1, "weak": 1, "more": 1}  # fmt: skip
"""What each status feature is divided by (for ``gold`` and ``time``: log(1 + x))."""

_LOG = ("gold", "time")


class NetHackEncoder(BaseFeaturesExtractor):
    """The encoder (module docstring) of :class:`~.env.NetHackLevels`' observations."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 256) -> None:
        super().__init__(observation_space, features_dim)
        self.chars, self.colours = nn.Embedding(256, 16), nn.Embedding(32, 4)
        self.map = nn.Sequential(
            nn.Conv2d(21, 16, 3, stride=2, padding=1), nn.ELU(),
            nn.Conv2d(16, 16, 3, stride=2, padding=1), nn.ELU(), nn.Flatten(),
        )  # fmt: skip
        self.crop = nn.Sequential(
            nn.Conv2d(40, 16, 3, padding=1), nn.ELU(),
            nn.Conv2d(16, 16, 3, padding=1), nn.ELU(), nn.Flatten(),
        )  # fmt: skip
        self.status = nn.Sequential(nn.Linear(len(STATUS), 32), nn.ELU())
        map_features = 16 * ((ROWS + 3) // 4) * ((COLUMNS + 3) // 4)
        self.head = nn.Sequential(
            nn.Linear(map_features + 16 * CROP * CROP + 32, features_dim), nn.ELU()
        )
        self.register_buffer("scale", torch.tensor([float(STATUS_SCALE[name]) for name in STATUS]))
        self.register_buffer("log", torch.tensor([name in _LOG for name in STATUS]))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        n = len(observations)
        chars, colours, trail, *crops, status = observations.split(list(LAYOUT.values()), dim=1)
        grid = torch.cat([self._cells(chars, colours), trail.unsqueeze(-1)], dim=-1)
        grid = grid.reshape(n, ROWS, COLUMNS, 21)
        window = torch.cat([self._cells(*crops[:2]), self._cells(*crops[2:])], dim=-1).reshape(
            n, CROP, CROP, 40
        )
        status = torch.where(self.log, torch.log1p(status.clamp(min=0)), status) / self.scale
        return self.head(torch.cat([
            self.map(grid.permute(0, 3, 1, 2)), self.crop(window.permute(0, 3, 1, 2)),
            self.status(status),
        ], dim=1))  # fmt: skip

    def _cells(self, chars: torch.Tensor, colours: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.chars(chars.long()), self.colours(colours.long())], dim=-1)

    @staticmethod
    def policy_kwargs(features_dim: int = 256) -> dict:
        """SB3 policy keyword arguments that make a policy use this encoder."""
        return dict(
            features_extractor_class=NetHackEncoder,
            features_extractor_kwargs=dict(features_dim=features_dim),
        )
