import logging
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
logging.getLogger("torchrl").setLevel(logging.WARNING)

from torchrl_oat.collectors import use_forkserver  # noqa: E402  (after MUJOCO_GL)

use_forkserver()  # the multiproc workers start as the recipes start them


@pytest.fixture(scope="session")
def mw_demos_dir(tmp_path_factory):
    """A small MetaWorld demo set: two tasks, four episodes each."""
    from torchrl_oat.demos import generate_demos

    out = tmp_path_factory.mktemp("demos") / "mw"
    generate_demos("metaworld", "coffee-pull,box-close", episodes=4, out=out, seed=0, progress=False)
    return out


@pytest.fixture(scope="session")
def mw_demos(mw_demos_dir):
    from torchrl_oat.demos import load_demos

    return load_demos(mw_demos_dir)
