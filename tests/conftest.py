import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
# one thread: small ops are fastest so, and two threads oversubscribe a loaded 2-core machine badly
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def anny_body():
    from dig_models.body import load_body_model

    return load_body_model("anny")
