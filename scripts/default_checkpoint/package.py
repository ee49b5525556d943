"""Copy a run's latest checkpoint into the package, without the optimizer state (keeps it small).

usage: python package.py RUN_DIR DEST_DIR
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from metadp_deploy.policy.checkpoint import latest_checkpoint

KEEP = ("config.json", "model.safetensors", "instructions.safetensors", "meta_snapshots.safetensors")


def main(run_dir: str, dest: str) -> int:
    src = latest_checkpoint(run_dir)
    if src is None:
        sys.stderr.write(f"no checkpoint in {run_dir}\n")
        return 1
    out = Path(dest)
    tmp = out.with_name(f".{out.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for name in KEEP:
        if (src / name).exists():
            shutil.copy2(src / name, tmp / name)
    (tmp / "SOURCE").write_text(f"{src.name}\n", encoding="utf-8")
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    size = sum(p.stat().st_size for p in out.iterdir())
    sys.stdout.write(f"packaged {src} -> {out} ({size / 1e6:.1f} MB)\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
