"""Cut PX4/pyulog's ``test/sample_px4_events.ulg`` (a PX4 SITL flight, BSD-3-Clause, see LICENSE) to a fixture.

Keeps the topics helijax reads, from one second before the vehicle is armed to the end, with the fields
tests/logwriters.py writes (the values are the log's own), and writes ``px4_sitl_flight.ulg`` beside this
script. Run from the repository root: ``python tests/data/px4/cut_sample.py PATH/sample_px4_events.ulg``.
"""

import os
import sys

import numpy as np
from pyulog import ULog

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from logwriters import ULOG_TOPICS, write_ulog  # noqa: E402

TOPICS = ("vehicle_attitude", "vehicle_local_position", "vehicle_angular_velocity", "vehicle_torque_setpoint",
          "vehicle_thrust_setpoint", "vehicle_status", "manual_control_setpoint")


def cut(src: str) -> dict:
    """Topic -> {field: values} of the kept window (array fields as [n, k])."""
    log = ULog(src, message_name_filter_list=list(TOPICS))
    data = {d.name: d.data for d in log.data_list if d.multi_id == 0}
    status = data["vehicle_status"]
    t0 = int(status["timestamp"][np.argmax(status["arming_state"] == 2)]) - 1_000_000
    out = {}
    for name in TOPICS:
        d = data[name]
        keep = d["timestamp"] >= t0 if name != "manual_control_setpoint" else np.ones(len(d["timestamp"]), bool)
        fields = {}
        for typ, field in ULOG_TOPICS[name]:
            if "[" in typ:
                n = int(typ.split("[")[1].rstrip("]"))
                fields[field] = np.stack([d[f"{field}[{i}]"][keep] for i in range(n)], axis=1)
            else:
                fields[field] = d[field][keep]
        out[name] = fields
    return out


if __name__ == "__main__":
    write_ulog(os.path.join(os.path.dirname(__file__), "px4_sitl_flight.ulg"), cut(sys.argv[1]))
