"""OpenMP's wait policy: passive on a busy machine, chosen before torch loads (mcnn.threads)."""

import os
import subprocess
import sys

import pytest

from mcnn.threads import BUSY_LOAD_PER_CPU, wait_policy


def test_busy_machines_wait_passively_and_idle_ones_keep_the_default():
    assert wait_policy(BUSY_LOAD_PER_CPU * 2, 2, {}, torch_loaded=False) == "PASSIVE"
    assert wait_policy(6.0, 2, {}, torch_loaded=False) == "PASSIVE"
    assert wait_policy(0.2, 2, {}, torch_loaded=False) is None


def test_a_users_setting_or_an_already_loaded_torch_is_left_alone():
    assert wait_policy(6.0, 2, {"OMP_WAIT_POLICY": "ACTIVE"}, torch_loaded=False) is None
    assert wait_policy(6.0, 2, {"GOMP_SPINCOUNT": "1000"}, torch_loaded=False) is None
    assert wait_policy(6.0, 2, {}, torch_loaded=True) is None  # libgomp has read it already


@pytest.mark.slow
def test_import_mcnn_sets_the_policy_before_torch_and_respects_the_users():
    code = "import os, sys, mcnn; print(os.environ.get('OMP_WAIT_POLICY')); print('torch' in sys.modules)"
    env = {**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["ACTIVE", "True"]
    env.pop("OMP_WAIT_POLICY")
    threshold = BUSY_LOAD_PER_CPU * (os.cpu_count() or 1)
    before = os.getloadavg()[0]
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    after = os.getloadavg()[0]
    if min(before, after) >= 1.2 * threshold:  # clearly busy throughout
        assert out.stdout.split()[0] == "PASSIVE"
    elif max(before, after) <= 0.8 * threshold:  # clearly idle throughout
        assert out.stdout.split()[0] == "None"
    else:  # the load crossed the threshold while the child started: either is right
        assert out.stdout.split()[0] in ("PASSIVE", "None")
