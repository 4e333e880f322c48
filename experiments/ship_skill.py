"""Copy a pre-training run's skill into the package's `skills/<robot>/`, in bfloat16 if that keeps
its success.

    python experiments/ship_skill.py RUN_DIR [--dtype auto|float32|bfloat16] [--tolerance 0.01]

Evaluates the run's skill twice on the same fixed goals (the run's own evaluation: 50 goals per
goal space), once with its float32 weights and once with them rounded to bfloat16. With `auto`
the bfloat16 copy is shipped when its mean success is within `--tolerance` of the float32 one.
Writes skill.json, policy.msgpack, the run's config.json and final_evaluation.json (with both
evaluations under "storage_check") to skills/<robot>/.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hsdjax import goal_spaces as gs
from hsdjax.agents.skill import POLICY_FILE, load_skill, skill_directory, write_skill
from hsdjax.train.pretrain import SkillPretrainConfig, make_pretrain

SKILLS = Path(__file__).resolve().parents[1] / "skills"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--dtype", default="auto", choices=["auto", "float32", "bfloat16"])
    p.add_argument("--tolerance", type=float, default=0.01)
    args = p.parse_args()

    run = Path(args.run_dir)
    skill_dir = skill_directory(run)
    skill = load_skill(skill_dir)
    saved = json.loads((run / "config.json").read_text())
    config = SkillPretrainConfig.from_json(saved.get("config", saved))
    trainer = make_pretrain(config, devices=jax.local_devices()[:1])
    names = gs.subset_names(trainer.env.goal_space)
    bf16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16).astype(jnp.float32), skill.params)

    results = {}
    for label, params in (("float32", skill.params), ("bfloat16", bf16)):
        t0 = time.perf_counter()
        out = jax.device_get(trainer.evaluate_jit(params))
        success = np.asarray(out["success"])
        results[label] = {"success_mean": float(success.mean()),
                          "success": dict(zip(names, success.tolist(), strict=True))}  # fmt: skip
        print(f"{label}: mean success {success.mean():.3f} ({time.perf_counter() - t0:.0f} s)")
    gap = abs(results["bfloat16"]["success_mean"] - results["float32"]["success_mean"])
    dtype = args.dtype
    if dtype == "auto":
        dtype = "bfloat16" if gap <= args.tolerance else "float32"
    print(f"mean success differs by {gap:.3f}: shipping {dtype}")

    robot = skill.config["robot"]
    dest = write_skill(SKILLS / robot, skill, dtype)
    shutil.copy(run / "config.json", dest / "config.json")
    final = json.loads((run / "final_evaluation.json").read_text())
    final["storage_check"] = {"shipped": dtype, "tolerance": args.tolerance, **results}
    (dest / "final_evaluation.json").write_text(json.dumps(final, indent=1))
    load_skill(dest)  # what was written loads
    print(f"wrote {dest} ({(dest / POLICY_FILE).stat().st_size / 1e6:.1f} MB of weights)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
