"""Reading recordings (`qspm record csv|plot`): tooling, not the recorder service. The plot
needs the `bench` extra (matplotlib)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from services.keys import Keys


def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else k, v, out)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _flatten(f"{prefix}_{i}", v, out)
    else:
        out[prefix] = value


def to_csv(mcap_file: Path, out_dir: Path) -> list[Path]:
    """One CSV per key: log_time_s plus the message's fields, lists flattened (q_0, q_1, ...)."""
    from mcap.reader import make_reader

    rows: dict[str, list[dict]] = {}
    with open(mcap_file, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages():
            flat: dict = {"log_time_s": message.log_time / 1e9}
            _flatten("", json.loads(message.data), flat)
            rows.setdefault(channel.topic, []).append(flat)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for topic, items in rows.items():
        path = out_dir / (topic.replace("/", "__") + ".csv")
        fields: list[str] = []
        for it in items:
            fields += [k for k in it if k not in fields]
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            w.writerows(items)
        files.append(path)
    return files


def plot(mcap_file: Path, out_png: Path, dev: str = "qspm1") -> Path:
    """Joint readings Q~ and the relative pose P_r over time, from a recording (Fig. 10 style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from mcap.reader import make_reader

    from planner.geometry import load_geometry
    from planner.rotations import wrap_pi

    keys = Keys(dev)
    js, cp = [], []
    with open(mcap_file, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(topics=[keys.encoders_js, keys.arm_cp]):
            m = json.loads(message.data)
            t = message.log_time / 1e9
            if channel.topic == keys.encoders_js:
                js.append([t, *m["q"], m["theta2c"]])
            else:
                cp.append([t, *m["zxz"]])
    if not js:
        raise ValueError(f"no {keys.encoders_js} samples in {mcap_file}")
    a = np.array(js)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for j, name in enumerate(["θ1A", "θ1B", "θ1C", "θ2C"]):
        ax1.plot(a[:, 0] - a[0, 0], np.degrees(a[:, 1 + j]), label=name)
    ax1.set_ylabel("Q̃ [°]")
    ax1.legend()
    if cp:
        b = np.array(cp)
        pr = np.degrees(wrap_pi(b[:, 1:] - load_geometry().workspace_centre))
        for j, name in enumerate(["ψr", "θr", "φr"]):
            ax2.plot(b[:, 0] - a[0, 0], pr[:, j], label=name)
        ax2.legend()
    ax2.set_ylabel("P_r [°]")
    ax2.set_xlabel("t [s]")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png
