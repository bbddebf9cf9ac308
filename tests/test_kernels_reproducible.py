"""The flow kernels give the same bits in every process: freshly compiled, loaded from the cache, or in
this process (no reassociation, only fused multiply-adds: ``fastmath={"contract"}``)."""
import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = r"""
import hashlib, sys
import numpy as np
import cortexflow as cf
from cortexflow.flows import ClosestPointOperator

bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.1, [-1] * 3, [1] * 3)
x = bm.band.points
tags = np.where(x[:, :1] > 0.3, -1.0, 1.0) * bm.normals[:, :, 0]
bm = cf.BandedManifold(bm.band, bm.closest, bm.normals, tags=tags, labels=(x[:, 2] > -0.2).astype(np.int32))
rng = np.random.default_rng(0)
u = rng.standard_normal((len(bm), 20))
if sys.argv[-1] == "groups":  # the flows of channel groups
    flows = ((cf.Beltrami(2.0, group=1), 8), (cf.JointBeltrami(2.0), 20))
elif sys.argv[-1] == "light":  # the extension and the heat flow: a fifth of the compilation
    flows = ((cf.Heat(), 3),)
else:
    flows = ((cf.Beltrami(2.0), 1), (cf.Beltrami(2.0), 3), (cf.JointTotalVariation(0.05), 20), (cf.Heat(), 3))
digest = hashlib.sha256(bm.extend(u).tobytes())
for flow, m in flows:
    op = ClosestPointOperator(bm, flow, m)
    out = np.empty((len(bm), m))
    digest.update(op(np.ascontiguousarray(u[:, :m]), out).tobytes())
    digest.update(np.float64(op.energy(np.ascontiguousarray(u[:, :m]))).tobytes())
if sys.argv[-1] == "flows":
    digest.update(cf.regularize(bm, u[:, :3], cf.Beltrami(2.0), 0.005).u.tobytes())
print(digest.hexdigest())
"""


def _digest_in_subprocess(cache_dir, part):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    root = Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, "-c", SCRIPT, part], env=env, capture_output=True, text=True, check=True)
    return done.stdout.strip().splitlines()[-1]


def _digests(cache_dir, part):
    """The digest freshly compiled (an empty cache), loaded from that cache, and in this process."""
    fresh = _digest_in_subprocess(cache_dir, part)
    cached = _digest_in_subprocess(cache_dir, part)
    import contextlib
    import io

    argv = sys.argv
    try:
        sys.argv = ["-c", part]
        with contextlib.redirect_stdout(io.StringIO()) as here:
            exec(SCRIPT, {})
    finally:
        sys.argv = argv
    return fresh, cached, here.getvalue().strip().splitlines()[-1]


def test_fresh_compilation_cached_code_and_this_process_agree_bit_for_bit(tmp_path):
    fresh, cached, here = _digests(tmp_path, "light")
    assert fresh == cached == here
    assert len(fresh) == len(hashlib.sha256(np.zeros(1).tobytes()).hexdigest())


# compiling every flow's kernels afresh takes 3-6 minutes on 2 cores (the test above compiles a fifth)
@pytest.mark.slow(reason="a fresh compilation of every flow's kernels (minutes); the extension and heat's are "
                         "tested by default; use --runslow")
def test_fresh_compilation_cached_code_and_this_process_agree_for_every_flow(tmp_path):
    fresh, cached, here = _digests(tmp_path, "flows")
    assert fresh == cached == here


# Measured: the Beltrami velocity of channel groups (group=1 on 8 channels) and JointBeltrami on 20
# channels differ in the last bits between a process that compiles the kernels and one that loads
# them from numba's cache (the flows above and the extension agree): in the block pass, at about half
# the nodes, every channel. The one-channel passes of kernels.fused3 differed the same way while they
# were three small functions (kernels.fused3._pass_of); the place in the block body is not found yet.
# Strict: it fails once they agree, so that this mark goes.
@pytest.mark.slow(reason="a fresh compilation of the channel-group kernels (minutes); use --runslow")
@pytest.mark.xfail(reason="compiled and cached kernels differ in the last bits for channel groups", strict=True)
def test_fresh_compilation_and_cached_code_agree_for_channel_groups(tmp_path):
    fresh, cached, here = _digests(tmp_path, "groups")
    assert fresh == cached == here


def test_each_instance_of_a_compiled_closure_has_its_own_name():
    """fused3 compiles its block pass and body once per channel count from one closure each. numba names
    a function's cache file and its symbol after its qualified name: under one name, two instances
    cached by different processes and loaded by a third ran one instance's code for both (frames of
    four channels computed as three; kernels.fused3._compiled)."""
    from cortexflow.kernels import fused3

    for instances in ((fused3._velocity_any, fused3._velocity_3), (fused3._velocity_body, fused3._velocity_body_3)):
        names = {f.py_func.__qualname__ for f in instances}
        assert len(names) == len(instances), names
