"""Pause and resume the follower mid-drive (realtime), and what it did.

Runs ``run_scenario --mode realtime`` on a drive where the leader goes
0.3 m/s, stands from 2 s to 6 s and then drives an arc; the follower is
deactivated at ``--pause-at`` (moving) and activated at ``--resume-at``.
From the bag: how long the brake took, the follower's speed at the zero
torque, the first QP step after the activation, D over the run; plots
D, v and the torques with the pause shaded.

    .venv/bin/python benchmarks/pause_resume.py [--png docs/pause_resume.png]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

DRIVE = "t,v,omega\n0,0.3,0\n2.0,0,0\n6.0,0.3,0.2\n8.0,0,0\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pause-at", type=float, default=1.5)
    ap.add_argument("--resume-at", type=float, default=3.5)
    ap.add_argument("--duration", type=float, default=8.5)
    ap.add_argument("--png", help="write the plot here")
    args = ap.parse_args(argv)
    from carry_follower.control import status as st
    from carry_follower.io.bag import BagReader, deserialize
    from carry_follower.ros.convert import odometry_to_state

    work = Path(tempfile.mkdtemp(prefix="pause_resume_"))
    csv = work / "drive.csv"
    csv.write_text(DRIVE)
    bag = work / "bag"
    cmd = [sys.executable, "-m", "carry_follower.tools.run_scenario",
           "--mode", "realtime", "--leader-twist", str(csv), "--duration",
           str(args.duration), "--pause-at", str(args.pause_at),
           "--resume-at", str(args.resume_at), "--record", str(bag),
           "--quiet"]
    print("running:", " ".join(cmd[2:]), file=sys.stderr)
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        print(res.stderr, file=sys.stderr)
        return 1
    rows, odom = [], {"leader": [], "follower": []}
    for topic, typ, t, cdr in BagReader(bag).messages(
            ["/follower_controller/status", "/leader/odom",
             "/follower/odom"]):
        m = deserialize(typ, cdr)
        if topic.endswith("status"):
            r = st.decode_many(m.layout.dim[0].label, [m.data])
            rows.append((t, {k: float(v[0]) for k, v in r.items()}))
        else:
            _, pose, twist = odometry_to_state(m)
            odom[topic.split("/")[1]].append((t, pose[0], pose[1], twist[0]))
    t0 = rows[0][0]
    src = np.array([r["source"] for _, r in rows])
    life = np.array([r["lifecycle_state"] for _, r in rows])
    ts = np.array([(t - t0) * 1e-9 for t, _ in rows])
    off = int(np.argmax(life == 2))
    zero = int(np.argmax(src == st.SOURCE_CODE["lifecycle_zero"]))
    on = off + int(np.argmax(life[off:] == 3))
    lead = np.array(odom["leader"], dtype=float)
    foll = np.array(odom["follower"], dtype=float)
    idx = np.clip(np.searchsorted(lead[:, 0], foll[:, 0]), 0, len(lead) - 1)
    d = np.hypot(lead[idx, 1] - foll[:, 1], lead[idx, 2] - foll[:, 2])
    tf = (foll[:, 0] - t0) * 1e-9
    v_at_off = rows[off][1]["v"]
    v_at_zero = rows[zero][1]["v"]
    print(f"deactivated at t={ts[off]:.2f} s with v={v_at_off:.3f} m/s; "
          f"{zero - off} brake step(s), zero torque at t={ts[zero]:.2f} s "
          f"(v={v_at_zero:.4f} m/s)")
    import re
    done = {m.group(2): float(m.group(1)) for m in re.finditer(
        r"t=([0-9.]+)s (deactivate|activate) the controller: done",
        res.stderr)}
    between = done["activate"] - done["deactivate"]
    # The first inactive record comes within one period of the
    # deactivation's answer, so this is the delay from the activation's
    # answer to the first QP step, give or take one period.
    print(f"activated {between:.2f} s after the deactivation (service "
          f"answers); first QP step {ts[on] - ts[off]:.2f} s after the "
          f"first inactive record: engaged ~{ts[on] - ts[off] - between:.2f}"
          f" s (+- one period) after the activation")
    band = rows[on][1]["d_min"], rows[on][1]["d_max"]
    after = tf >= ts[on]
    out = d[after] > band[1]
    back = tf[after][np.argmax(~out)] - ts[on] if out.any() else 0.0
    held = d[after][tf[after] >= ts[on] + back]
    print(f"D at the activation {d[after][0]:.3f} m (band [{band[0]}, "
          f"{band[1]}]); back in the band {back:.2f} s later, then "
          f"[{held.min():.3f}, {held.max():.3f}] m to the end")
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        ax[0].plot(tf, d, label="D")
        ax[0].axhline(band[0], color="r", ls="--", lw=1)
        ax[0].axhline(band[1], color="r", ls="--", lw=1, label="band")
        ax[0].set_ylabel("D [m]")
        ax[1].plot(tf, foll[:, 3], label="follower v")
        ax[1].plot((lead[:, 0] - t0) * 1e-9, lead[:, 3], label="leader v")
        ax[1].set_ylabel("v [m/s]")
        ax[2].step(ts, [r["torque_right"] for _, r in rows], where="post",
                   label="u_r")
        ax[2].step(ts, [r["torque_left"] for _, r in rows], where="post",
                   label="u_l")
        ax[2].set_ylabel("torque [N m]")
        ax[2].set_xlabel("t [s]")
        for a in ax:
            a.axvspan(ts[off], ts[on], color="0.85", label="inactive")
            a.legend(loc="upper right", fontsize=8)
            a.grid(alpha=0.3)
        ax[0].set_title("deactivate while moving, activate again "
                        "(realtime run)")
        fig.tight_layout()
        Path(args.png).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.png, dpi=90)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
