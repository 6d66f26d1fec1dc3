"""The shared shape of the simulator-state experts: a TensorDict module over one unbatched env whose action
comes from the simulator's state (``act()``), not from the observation it is handed."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_oat import keys


class ScriptedExpert(TensorDictModuleBase):
    """Writes ``"action" [D]`` from :meth:`act`; subclasses read their env's simulator and plan there."""

    in_keys = [keys.OBS]
    out_keys = [keys.ACTION]

    def act(self) -> np.ndarray:
        """The next action, from the simulator's current state."""
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError(f"{type(self).__name__} drives a single (unbatched) env")
        tensordict.set(keys.ACTION, torch.as_tensor(self.act(), dtype=torch.float32))
        return tensordict
