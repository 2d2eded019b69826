"""scripts/profile_slam.py: nested phase timers and the phase table of a short CPU run."""
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import profile_slam  # noqa: E402


def test_nested_phases_give_inclusive_and_self_times():
    syncs = []
    timer = profile_slam.PhaseTimer(sync=lambda: syncs.append(1))

    def inner():
        time.sleep(0.02)

    wrapped_inner = timer.wrap("inner", inner)

    def outer():
        wrapped_inner()
        wrapped_inner()
        time.sleep(0.01)
        return 7

    assert timer.wrap("outer", outer)() == 7
    outer_phase, inner_phase = timer.phases["outer"], timer.phases["outer > inner"]
    assert outer_phase.calls == 1 and inner_phase.calls == 2
    assert inner_phase.total >= 0.04 and outer_phase.total >= inner_phase.total + 0.01
    assert abs(outer_phase.inner - inner_phase.total) < 1e-12  # self time = total - the phases inside
    assert len(syncs) == 6  # the device synchronised at both ends of every phase
    table = profile_slam.table(timer.phases, frames=2).splitlines()
    assert table[2].startswith("| outer | 1 |") and table[3].startswith("| outer > inner | 2 |")


def test_a_short_cpu_run_prints_its_phases():
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "profile_slam.py"), "--cfg", "default", "--frames", "2",
                           "--device", "cpu", "--set", "mapping.first_frame_iters=3", "--set", "mapping.iters=2",
                           "--set", "tracking.iters=2", "--set", "render.cpu_threads=1",
                           "--set", "output.export_usd=false", "--set", "output.export_ply=false"],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = {line.split("|")[1].strip(): line for line in done.stdout.splitlines() if line.startswith("| ")}
    assert rows["map_frames"].split("|")[2].strip() == "2"  # one call a frame
    assert rows["track_frame"].split("|")[2].strip() == "1"  # frame 1 only
    assert int(rows["map_frames > step (eager)"].split("|")[2]) == 3 + 2  # the CPU runs every step eagerly
    assert "semantics.finish" in rows


def test_unknown_config_key_is_a_clear_error():
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "profile_slam.py"), "--set", "mapping.iterz=2"],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2 and done.stderr.startswith("error: ") and "Traceback" not in done.stderr
