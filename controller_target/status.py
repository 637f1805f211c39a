"""The ``status`` reply, formatted from a snapshot on the admin thread (never on the loop).

A snapshot is a dict of copies the control thread took at a tick boundary:
``{"firmware": Firmware.snapshot(), "timing": Executive.timing_snapshot()}`` (timing is
absent in-process). Formatting it (percentiles, RMSE) costs the same whatever the length
of the run: the statistics are fixed-size histograms and running sums.
"""

from __future__ import annotations


def _r(x: float, nd: int = 6) -> float:
    return round(float(x), nd)


def status_reply(snap: dict) -> dict:
    fw = snap["firmware"]
    rmse, max_abs = fw["tracking"].rmse_and_max()
    out = {"tick": fw["tick"], "t_s": _r(fw["t_s"]), "state": fw["state"],
           "last_transition": fw["last_transition"],
           "gains": {"kp": fw["kp"].tolist(), "kd": fw["kd"].tolist(), "ki": fw["ki"].tolist()},
           "law": fw["law"], "friction_comp_kf": fw["kf"].tolist(),
           "smith_delay_s": fw["smith_delay_s"],
           "q_rad": fw["q"].tolist(), "q_ref_rad": fw["q_ref"].tolist(),
           "duty": fw["duty"].tolist(),
           "rmse_rad": rmse, "max_abs_err_rad": max_abs,
           "temperature_c": fw["temperature_c"].tolist(),
           "gain_changes": fw["gain_changes"]}
    t = snap.get("timing")
    if t is not None:
        out["timing"] = {"ticks": t["ticks"], "overruns": t["overruns"],
                         "lateness_us": t["lateness"].summary_us(),
                         "compute_us": t["compute"].summary_us(), "rtt_us": t["rtt"].summary_us(),
                         "stale_ticks": fw["stale_ticks"], "reconnects": t["reconnects"],
                         "wall_s": round(t["wall_s"], 6),
                         "states_duplicated": t["states_duplicated"],
                         "states_missing": t["states_missing"], "send_stalls": t["send_stalls"]}
    if "admin" in snap:
        out["admin"] = snap["admin"]
    return out
