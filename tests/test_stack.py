"""The dependency stack: MJX steps a batch without deadlocking and agrees with
C MuJoCo; open3d imports (it needs libusb from the system).

The MJX check runs in a subprocess under a timeout: a jax whose CPU thread pool
deadlocks inside mjx.step (jax 0.10.x on 2 cores) blocks in C++, where no
in-process timeout can interrupt it, so the hang must become a failure here.
"""

import subprocess
import sys
import textwrap

MJX_TIMEOUT_S = 420

MJX_SCRIPT = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, mujoco, numpy as np
    from mujoco import mjx

    # Two free bodies (12 dofs: a batched Cholesky in every step) on a plane.
    xml = '''
    <mujoco>
      <option timestep="0.002" integrator="implicitfast" cone="elliptic"/>
      <worldbody>
        <geom type="plane" size="1 1 0.1"/>
        <body pos="0 0 0.05"><freejoint/><geom type="box" size="0.02 0.02 0.02" mass="0.1"/></body>
        <body pos="0.1 0 0.05"><freejoint/><geom type="sphere" size="0.02" mass="0.05"/></body>
      </worldbody>
    </mujoco>'''
    m = mujoco.MjModel.from_xml_string(xml)
    mx = mjx.put_model(m)
    heights = np.array([0.03, 0.05, 0.08, 0.12])
    steps = 40

    def rollout(h):
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[2].set(h))
        d = jax.lax.fori_loop(0, steps, lambda i, d: mjx.step(mx, d), d)
        return d.qpos

    q_mjx = np.asarray(jax.jit(jax.vmap(rollout))(jnp.asarray(heights, jnp.float32)))

    q_c = []
    for h in heights:
        d = mujoco.MjData(m)
        d.qpos[2] = h
        for _ in range(steps):
            mujoco.mj_step(m, d)
        q_c.append(d.qpos.copy())
    print(json.dumps(dict(mjx=q_mjx.tolist(), c=np.array(q_c).tolist())))
    """
)


def test_batched_mjx_step_terminates_and_matches_c_mujoco():
    try:
        out = subprocess.run(
            [sys.executable, "-c", MJX_SCRIPT], capture_output=True, text=True, timeout=MJX_TIMEOUT_S
        )
    except subprocess.TimeoutExpired as e:
        raise AssertionError(
            f"a batched mjx.step did not finish in {MJX_TIMEOUT_S} s: the installed jax deadlocks "
            "MJX on this CPU (see README, 'Why the pins')"
        ) from e
    assert out.returncode == 0, out.stderr[-3000:]
    import json

    import numpy as np

    res = json.loads(out.stdout.strip().splitlines()[-1])
    q_mjx, q_c = np.array(res["mjx"]), np.array(res["c"])
    assert q_mjx.shape == (4, 14)
    # Falling bodies: the higher drops end higher, and MJX tracks C MuJoCo.
    np.testing.assert_allclose(q_mjx, q_c, atol=2e-4)  # measured 2e-5
    assert np.all(np.diff(q_c[:, 2]) > 0)


def test_open3d_imports_with_its_system_library():
    out = subprocess.run(
        [sys.executable, "-c", "import open3d; print(open3d.__version__)"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, "open3d failed to import (apt-get install libusb-1.0-0?):\n" + out.stderr[-2000:]
    assert out.stdout.strip().split(".")[0] == "0"
