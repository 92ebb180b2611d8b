"""What `avfleet bench` reports of its sections: the targets met or missed, the headline figures, the
comparison with an earlier run, the machine, and the Markdown of docs/BENCHMARKS.md."""

from __future__ import annotations

import os
import platform
import statistics
from pathlib import Path

from benchmarks import fault_cost, flood_cost, ray_rollouts, record_cost, scenario_overhead, swap_cost, update_cost
from benchmarks.sections import SCALING_DRIVER, SCALING_PROCESSES

# The sections that `avfleet bench` runs only when asked (--sections): each its own module, measuring
# and writing its part of the report, in the report's order.
COST_SECTIONS = {"overhead": scenario_overhead, "fault": fault_cost, "record": record_cost, "swap": swap_cost,
                 "flood": flood_cost, "update": update_cost}

# -- targets and the report ----------------------------------------------------------------------------

def targets(res: dict) -> list[tuple[str, str, bool | None]]:
    """(target, measured, met) of issue-level goals; None where the section did not run. A figure
    from a section measured on a loaded machine says so beside its value."""
    out = []
    fleet = res.get("fleet", {}).get("modes", {}).get("processes")
    scale = res.get("scaling", {})

    def measured(section: str, text: str) -> str:
        loaded = res.get("load", {}).get(section, {}).get("loaded")
        return f"{text} (loaded machine)" if loaded else text

    if fleet:
        out.append((f"control latency p99 < 20 ms at merge2 size ({res['fleet']['scenario']}, processes mode, "
                    f"pool {res['fleet']['pool']})",
                    measured("fleet", f"{fleet['latency_p99_ms']:.1f} ms"), fleet["latency_p99_ms"] < 20))
    if "merge2-x4" in scale:
        p99 = scale["merge2-x4"]["latency_ms"]["p99"]
        out.append(("control latency p99 < 50 ms at 4x (merge2-x4)", measured("scaling", f"{p99:.1f} ms"), p99 < 50))
    if "merge2-x8" in scale:
        rtf = scale["merge2-x8"]["real_time_factor"]
        out.append(("lockstep at 8x at least 10x real time (merge2-x8)", measured("scaling", f"{rtf:.1f}x"),
                    rtf >= 10))
    if "merge2-x4" in scale and "merge2" in scale:
        a, b = scale["merge2-x4"]["cpu_per_av_step_ms"], scale["merge2"]["cpu_per_av_step_ms"]
        out.append(("CPU per AV-step at 4x no more than at 1x",
                    measured("scaling", f"{a:.2f} against {b:.2f} ms ({a / b:.2f}x)"), a <= b))
    if "train" in res:
        r = res["train"]["ratio"]
        out.append((f"training at least 50% of libsumo on all {res['train']['cores']} cores",
                    measured("train", f"{100 * r:.0f}%"), r >= 0.5))
    for name, r in res.get("overhead", {}).get("contexts", {}).items():
        if not r["command_all"]:
            ratio = r["ratio"]["wall_median"]
            out.append((f"MergeSimulation at most {scenario_overhead.TARGET_RATIO}x raw SUMO's time ({name})",
                        measured("overhead", f"{ratio:.2f}x"), ratio <= scenario_overhead.TARGET_RATIO))
    if "fault" in res:
        r = res["fault"]["ratio"]
        out.append((f"an episode with a controller killed at most {fault_cost.TARGET_RATIO}x a clean one",
                    measured("fault", f"{r:.2f}x"), r <= fault_cost.TARGET_RATIO))
    if "swap" in res:
        s = res["swap"]
        out.append(("no step slower than the lockstep deadline while a swap loads",
                    measured("swap", f"{s['slowest_step_ms']:.1f} ms against {s['deadline_ms']:.0f} ms"),
                    s["slowest_step_ms"] < s["deadline_ms"] and all(r["ok"] for r in s["swaps"])))
    return out


def headline(res: dict) -> dict[str, float]:
    """The figures a rerun is compared on (``--compare``), by name."""
    out = {}
    for key in ("libsumo", "idm"):
        if "sim" in res:
            out[f"simulation: {key} steps/s"] = res["sim"][key]["steps_per_s"]
    for key in ("per_vehicle", "batched"):
        if "eval" in res:
            out[f"eval {key.replace('_', ' ')}: s per episode"] = res["eval"][key]["wall_s"]
    if "train" in res:
        out["training: steps/s"] = res["train"]["train"]["steps_per_s"]
        out["training: share of libsumo on all cores"] = res["train"]["ratio"]
    for name, r in res.get("fleet", {}).get("modes", {}).items():
        out[f"fleet {name}: episode s"] = r["wall_s"]
        out[f"fleet {name}: p99 ms"] = r["latency_p99_ms"]
        out[f"fleet {name}: CPU per AV-step ms"] = r["cpu_per_av_step_ms"]
    for name, r in res.get("scaling", {}).items():
        out[f"{name}: step wall ms"] = r["step_wall_ms"]
        out[f"{name}: CPU per AV-step ms"] = r["cpu_per_av_step_ms"]
        out[f"{name}: p99 ms"] = r["latency_ms"]["p99"]
        out[f"{name}: real-time factor"] = r["real_time_factor"]
    for name, r in res.get("overhead", {}).get("contexts", {}).items():
        out[f"overhead {name}: MergeSimulation / raw SUMO"] = r["ratio"]["wall_median"]
    if "fault" in res:
        out["fault: killed / clean episode"] = res["fault"]["ratio"]
    if "record" in res:
        out["record: recorded / plain episode"] = res["record"]["ratio"]
    if "swap" in res:
        out["swap: slowest step ms"] = res["swap"]["slowest_step_ms"]
    for name in ("untrained", "trained"):
        if "update" in res:
            out[f"update, {name} policy: random / by-width epoch"] = res["update"][name]["ratio"]
    for name, us in res.get("flood", {}).get("us_per_message", {}).items():
        out[f"flood {name}: us per message"] = us
    return {k: v for k, v in out.items() if v is not None}


def comparison(res: dict, earlier: dict, name: str) -> list[str]:
    """The report's table of ``res``'s headline figures against those of ``earlier`` (another run's JSON)."""
    now, then = headline(res), headline(earlier)
    shared = [k for k in now if then.get(k)]
    if not shared:
        return []
    ratios = [now[k] / then[k] for k in shared]
    spread = sorted(max(r, 1 / r) - 1 for r in ratios)  # symmetric: a halving counts as a doubling
    lines = [f"## Against an earlier run ({name})", "",
             f"The earlier run's load average at its start: "
             f"{', '.join(f'{x:.2f}' for x in earlier['machine']['loadavg_start'])}. Of {len(shared)} figures, "
             f"half moved less than {100 * statistics.median(spread):.0f}%, and the most {100 * spread[-1]:.0f}%.", "",
             "| figure | this run | earlier | ratio |", "|---|---|---|---|"]
    g = lambda v: f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"  # noqa: E731
    lines += [f"| {k} | {g(now[k])} | {g(then[k])} | {r:.2f} |" for k, r in zip(shared, ratios)]
    return lines + [""]


def machine() -> dict:
    import libsumo
    import torch

    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.machine())
    mem = int(Path("/proc/meminfo").read_text().split()[1]) / 2**20
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem, 1), "python": platform.python_version(),
            "sumo": libsumo.getVersion()[1].removeprefix("SUMO "), "torch": torch.__version__,
            "kernel": platform.release(), "loadavg_start": os.getloadavg()}


# The report's hand-written part: kept from the file being replaced, from this heading to the end.
NOTES_HEADING = "## Where the time goes"


def kept_notes(out: Path) -> str:
    text = out.read_text() if out.exists() else ""
    return text[text.index(NOTES_HEADING):] if NOTES_HEADING in text else ""


def load_note(res: dict, section: str) -> list[str]:
    """The line under a section's table: the machine's load around it, and a flag when it was loaded."""
    load = res.get("load", {}).get(section)
    if load is None:
        return []
    waited = load.get("settled_s", 0.0)
    line = ((f"After {waited:.0f} s waiting for the load average to fall to the cores' count: " if waited >= 1 else "")
            + f"Load: average {load['loadavg_before']:.2f} before, {load['loadavg_after']:.2f} after; threads of other "
            f"processes runnable: {load['others_runnable_mean']:.1f} on average (at most "
            f"{load['others_runnable_max']}) on {load['cores']} cores"
            + (f", beside {load['ours_runnable_mean']:.1f} of the bench's own" if "ours_runnable_mean" in load else "")
            + ".")
    if load["loaded"]:
        line += (" **Measured on a loaded machine (above the cores' count, or other work taking cores the section "
                 "wanted): these figures are not results; "
                 "rerun on a quiet machine.**")
    return ["", line]


def _update_name(update: dict) -> str:
    order = "minibatches by width" if update["minibatch_order"] == "by-width" else "random minibatches"
    return f"{update['update_epochs']} epochs of {order} of {update['minibatch_steps']} steps"


def train_rows(t: dict) -> list[str]:
    """The training rows of the throughput table (the default update, the run's own where it differs,
    and the default's collection alone: what no update could beat), and each update's split."""
    every = t["libsumo_all_cores"]["steps_per_s"]
    rows = []
    for r, what in ((t["train"], "training, the default update"), (t.get("run_update"), "training, the run's update")):
        if r:
            rows.append(f"| {what} ({_update_name(r['update'])}; 2 rollout workers) | {r['steps_per_s']:.0f} | "
                        f"**{100 * r['steps_per_s'] / every:.0f}%** |")
    c = t["train"].get("collect_steps_per_s")
    if c:
        rows.append(f"| collection alone (its rollouts, no update) | {c:.0f} | {100 * c / every:.0f}% |")
    rows.append("")
    rows += [f"Per iteration, {_update_name(r['update'])}: collection {r['collect_s_per_iter']:.2f} s, "
             f"update {r['update_s_per_iter']:.2f} s." for r in (t["train"], t.get("run_update")) if r]
    return rows


def markdown(res: dict, command: str, notes: str = "", compared: list[str] = ()) -> str:
    f = lambda v, d=2: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    m = res["machine"]
    lines = ["# Benchmarks", "",
             f"Written by `{command}` (medians of repeated runs where a section repeats; every speed beside its",
             "baseline measured in the same run). Rerun it to refresh this file; `--compare` an earlier run's JSON",
             "gives every headline figure beside that run's, which shows how far they move between runs on this",
             f"machine. The section \"{NOTES_HEADING[3:]}\" at the end is written by",
             "hand, each figure with its command, and kept when the file is rewritten. Under each section, the",
             "machine's load around it; a section is flagged as measured on a loaded machine when the load average",
             "before it was above the cores' count, or when its own runnable threads and other processes' together",
             "were, with the others holding at least half a core (a program starting beside it takes a core).", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB; Linux {m['kernel']}; Python "
             f"{m['python']}, SUMO {m['sumo']}, torch {m['torch']}; load average at the start "
             f"{', '.join(f'{x:.2f}' for x in m['loadavg_start'])}, at the end "
             f"{', '.join(f'{x:.2f}' for x in res['loadavg_end'])}. Plan: {res['plan']}.", ""]
    if "sim" in res:
        s = res["sim"]
        lines += [f"## Simulation ({res['scenario']}, one episode of {s['libsumo']['runs'][0]['steps']} control steps)",
                  "",
                  "| run | wall s | CPU s | control steps/s | vs libsumo |", "|---|---|---|---|---|"]
        for name, key in (("libsumo (IDM, no observations)", "libsumo"),
                          ("IDM baseline through MergeSimulation", "idm")):
            lines.append(f"| {name} | {f(s[key]['wall_s'], 3)} | {f(s[key]['cpu_s'], 3)} | "
                         f"{s[key]['steps_per_s']:.0f} | {s[key]['wall_s'] / s['libsumo']['wall_s']:.2f}x time |")
        lines += [*load_note(res, "sim"), ""]
    if "eval" in res:
        e = res["eval"]
        base = res.get("sim", {}).get("idm")
        lines += [f"## Evaluation (`avfleet eval --policy {res['policy']}`, {res['scenario']} seed 0)", "",
                  "| evaluation | wall s per episode | control steps/s | vs IDM baseline |", "|---|---|---|---|"]
        for name, key in (("per vehicle (each AV decides alone, as the fleet)", "per_vehicle"),
                          ("batched (one forward over all AVs)", "batched")):
            ratio = f"{e[key]['wall_s'] / base['wall_s']:.2f}x time" if base else "n/a"
            lines.append(f"| {name} | {f(e[key]['wall_s'], 3)} | {e[key]['steps_per_s']:.0f} | {ratio} |")
        lines += [*load_note(res, "eval"), ""]
    if "train" in res:
        t = res["train"]
        lines += ["## Training throughput", "",
                  f"PPO iterations of a copy of `{t['run']}` (the periodic default's run: its weights, optimiser",
                  f"state and settings), {t['train']['steady_iterations']} timed after one warm-up iteration, against",
                  f"libsumo stepping {t['scenario']} with every AV on IDM (`benchmarks.libsumo_episodes`), in one",
                  f"process and in {t['cores']} at once (every core).", "",
                  "| what | env steps/s | vs libsumo on all cores |", "|---|---|---|",
                  f"| libsumo, 1 process | {t['libsumo_one_process']['steps_per_s']:.0f} | "
                  f"{t['libsumo_one_process']['steps_per_s'] / t['libsumo_all_cores']['steps_per_s']:.2f} |",
                  f"| libsumo, {t['cores']} processes | {t['libsumo_all_cores']['steps_per_s']:.0f} | 1.00 |",
                  *train_rows(t), *load_note(res, "train"), ""]
    if "fleet" in res:
        fl = res["fleet"]
        lines += [f"## The fleet per mode ({fl['scenario']}, pool {fl['pool']}, lockstep, seed 0)", "",
                  f"Against the per-vehicle evaluation of the same episode ({f(fl['eval_per_vehicle_wall_s'], 3)} s).",
                  "CPU per AV-step: the bridge's and every controller process's CPU from \"fleet ready\" to the end,",
                  "over the AV-steps the fleet was asked to control. Memory: each controller process's RSS and PSS",
                  "(its share of pages shared with the fork server and the other controllers) per controller node.", "",
                  "| mode | episode s | vs eval | p50 ms | p99 ms | ready s | CPU per AV-step ms | RSS / PSS MiB per "
                  "controller | same metrics as eval |", "|---|---|---|---|---|---|---|---|---|"]
        for name, r in fl["modes"].items():
            mem = r["memory_kib_per_controller"]
            mem_s = "n/a" if not mem else f"{mem['rss'] / 1024:.0f} / {mem['pss'] / 1024:.0f}"
            lines.append(f"| {name} | {f(r['wall_s'])} | {f(r['ratio_to_eval'])}x | {f(r['latency_p50_ms'], 1)} | "
                         f"{f(r['latency_p99_ms'], 1)} | {f(r['fleet_ready_s'], 1)} | {f(r['cpu_per_av_step_ms'])} | "
                         f"{mem_s} | {'yes' if r['parity'] else '**no**'} |")
        lines += [*load_note(res, "fleet"), ""]
    if "scaling" in res:
        lines += ["## Scaling (hybrid fleet, lockstep, seed 0)", "",
                  "Merge2 and its dense presets (docs/networks.md, \"The dense presets\"); a slot for the",
                  f"most AVs seen at once under IDM, in {SCALING_PROCESSES} controller processes, each AV driven by",
                  f"`{' '.join(SCALING_DRIVER)}` through its controller node (the merge2 policy holds the dense",
                  "presets' AVs at their entrances, so they would not be on the road). Real-time factor: simulated",
                  "seconds per wall-clock second (one control step is one simulated second).", "",
                  "| scenario | steps | AVs on the road (mean) | pool / per process | step wall ms | bridge CPU "
                  "ms/step | CPU per AV-step ms | p50 ms | p99 ms | real-time factor |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in res["scaling"].items():
            lines.append(f"| {name} | {r['steps']} | {r['mean_avs']:.1f} | {r['pool']} / {r['nodes_per_process']} | "
                         f"{f(r['step_wall_ms'], 1)} | {f(r['bridge_cpu_per_step_ms'])} | "
                         f"{f(r['cpu_per_av_step_ms'])} | "
                         f"{f(r['latency_ms']['p50'], 1)} | {f(r['latency_ms']['p99'], 1)} | "
                         f"{f(r['real_time_factor'], 1)}x |")
        lines += [*load_note(res, "scaling"), ""]
    if "ray" in res:
        lines += [*ray_rollouts.markdown(res["ray"]), *load_note(res, "ray"), ""]
    for name, module in COST_SECTIONS.items():
        if name in res:
            lines += [*module.markdown(res[name]), *load_note(res, name), ""]
    lines += ["## Targets", "", "| target | measured | met |", "|---|---|---|"]
    lines += [f"| {t} | {v} | {'yes' if ok else '**no**'} |" for t, v, ok in res["targets"]]
    lines += ["", *compared] if compared else []
    text = "\n".join(lines) + "\n"
    return text + ("\n" + notes if notes else "")
