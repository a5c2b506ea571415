"""The residual labels' z component and lateral size, and the measured force at each sample's state, per region
of the full TER-DAgger samples built with X_h from the approach pose (``human_from="approach"``, the default
until this diagnostic), with the human region split by the simulated human's phase (the settle hold at
the approach pose / insertion above or below 20 mm).

Heights are above the demonstration's last pose (the inserted plug); dz > 0 means the label moves the target
up relative to the base action. Recomputes the samples from the corrections store (no images read); `demo_settle`
is the measured force over the settle hold of the 100 scripted demonstrations the base was trained on.

    python scripts/human_region_labels.py two_pin > results/cpu/diagnostics/two_pin_human_region_labels.json
"""
import json
import sys

import numpy as np

from terdagger.data import EpisodeStore
from terdagger.editing import REGIONS, residual_samples
from terdagger.experiments.dagger import _split
from terdagger.experts.scripted import PHASE_SETTLE

task = sys.argv[1]
corr = EpisodeStore.open(f"runs/cpu/{task}/ter/corrections.zarr")
groups: dict[str, list] = {}
for i in range(len(corr)):
    ep = corr.get_episode(i, keys=["ee_pose", "base_action", "phase", "ee_wrench"])
    b, h = _split(ep, corr.episode_meta(i), "approach")  # keep the settle hold: it is what this measures
    smp = residual_samples(b["ee_pose"], b["base_action"], h["ee_pose"], h["base_action"], n_points=20)
    z_end = h["ee_pose"][-1, 2]
    for reg, src, t, state, res in zip(smp.region, smp.source, smp.t, smp.state, smp.residual):
        force_n = np.linalg.norm((b if src == 0 else h)["ee_wrench"][t, :3])  # the measured force at that state
        name = REGIONS[reg]
        height = state[2] - z_end
        if name == "human":
            name = ("human/settle" if h["phase"][t] == PHASE_SETTLE else
                    "human/insert above 20 mm" if height > 0.02 else "human/insert below 20 mm")
        groups.setdefault(name, []).append((1e3 * height, 1e3 * res[2], 1e3 * np.hypot(res[0], res[1]), force_n))
out = {}
for name, v in sorted(groups.items()):
    a = np.asarray(v)  # height [mm], dz [mm], lateral [mm], force [N]
    out[name] = {"samples": len(a), "height_mm_median": round(float(np.median(a[:, 0])), 1),
                 "dz_mm_mean": round(float(a[:, 1].mean()), 2),
                 "dz_mm_percentiles_5_25_50_75_95": [round(float(x), 1) for x in np.percentile(a[:, 1], [5, 25, 50, 75, 95])],
                 "fraction_up": round(float((a[:, 1] > 0).mean()), 2),
                 "lateral_mm_median": round(float(np.median(a[:, 2])), 2),
                 "force_n_median": round(float(np.median(a[:, 3])), 2)}
# the same settle hold in the 100 scripted demonstrations the base policy was trained on
demos = EpisodeStore.open(f"runs/cpu/{task}/demos.zarr")
f_demo = [np.linalg.norm(ep["ee_wrench"][ep["phase"] == PHASE_SETTLE, :3], axis=1)
          for ep in (demos.get_episode(i, keys=["ee_wrench", "phase"]) for i in range(len(demos)))]
demo_settle = {"demos": len(demos), "steps": int(sum(map(len, f_demo))),
               "force_n_median": round(float(np.median(np.concatenate(f_demo))), 2)}
print(json.dumps({"task": task, "corrections": len(corr), "regions": out, "demo_settle": demo_settle}, indent=1))
