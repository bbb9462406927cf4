"""Plain-text console reports: a run's summary, its gusts and detection, ``advise``'s
report and the breadth index, as the command line prints them.

Each function takes the JSON-ready dictionaries the library writes (``summary.json``,
:func:`commsched.experiments.robustness.breadth_index`'s report) and returns text; none
imports anything heavy, so that the command line starts fast.
"""

from __future__ import annotations

from typing import Any

__all__ = ["format_advice", "format_breadth", "format_detection", "format_gusts",
           "format_summary", "format_value", "header_line"]


def format_value(entry: dict[str, Any]) -> str:
    mean = entry.get("mean")
    low, high = entry.get("ci95") or (None, None)
    if mean is None:
        return "diverged"
    if low is None:
        return f"{mean:.4g}"
    return f"{mean:.4g} [{low:.4g}, {high:.4g}]"


def _number(value: Any) -> str:
    return "inf" if value is None else f"{value:.4g}"


def _schedule_at(summary: dict[str, Any], name: str, start: int) -> dict[str, Any] | None:
    """The optimised table a policy (or the candidate an adaptive policy follows) used in
    the phase from ``start``, from ``policy_details``."""
    details = (summary.get("policy_details") or {}).get(name) or {}
    for entry in [*details.get("phases", ()), *details.get("decisions", ())]:
        if entry.get("step") == start and entry.get("schedule"):
            return entry["schedule"]
    return None


def header_line(name: str | None, runs: int, steps: int, seed: Any) -> str:
    return (f"{name or 'scenario'}: {runs} run{'' if runs == 1 else 's'} x {steps} steps, "
            f"seed {seed}")


def format_summary(summary: dict[str, Any], header: bool = True) -> str:
    """A readable console table of a run's ``summary.json`` (``header``: with its first
    line, the experiment, runs, steps and seed)."""
    lines = []
    if header:
        lines.append(header_line(summary.get("experiment"), summary["runs"], summary["steps"],
                             summary.get("seed")))
    policies = summary["policies"]
    width = max(len(p) for p in policies) + 2
    for phase in summary["phases"]:
        criterion = phase.get("criterion", {})
        verdicts = ", ".join(f"{k} criterion -> {v}" for k, v in criterion.items())
        lines.append(f"  steps {phase['start']}-{phase['stop'] - 1}"
                     + (f"  ({verdicts})" if verdicts else ""))
        for name in policies:
            value = format_value(phase["mean_squared_error"][name])
            tx = phase["transmissions_per_step"][name]
            line = (f"    {name:<{width}} mean squared error {value}   "
                    f"transmissions/step {tx:.2f}")
            loss = (phase.get("loss_rate") or {}).get(name)
            if loss:      # a lossy channel: what arrived
                line += (f"   delivered/step {phase['delivered_per_step'][name]:.2f} "
                         f"(loss {100 * loss:.1f}%)")
            collisions = (phase.get("collisions_per_step") or {}).get(name)
            if collisions:  # contention: messages lost because two shared a channel
                line += f"   collisions/step {collisions:.2f}"
            choice = (phase.get("adaptive") or {}).get(name)
            if choice:    # an adaptive policy: the candidate it follows in this phase
                line += f"   -> {choice}"
            shares = _detected_shares(summary, name, phase["start"], phase["stop"])
            if shares:    # with detected changes: the runs' candidates in this phase
                line += f"   -> {shares}"
            lines.append(line)
            schedule = _schedule_at(summary, name, phase["start"])
            if schedule:
                lines.append(f"    {'':<{width}} optimised table: cycle {schedule['cycle']}, "
                             f"exact {schedule['objective']} at delta = 0 "
                             f"{_number(schedule['cost'])} (round-robin "
                             f"{_number(schedule['round_robin_cost'])}, "
                             f"{schedule['channel']} channel)")
    lines.extend(format_detection(summary.get("detection") or {}))
    lines.extend(format_gusts(summary.get("gusts") or [], width))
    check = summary.get("paper_check")
    if check:
        observed = ", ".join(f"{p['expected']}:{'ok' if p['holds'] else 'NO'}"
                             for p in check["phases"])
        verdict = ("reproduces the paper's described pattern" if check["holds"]
                   else "does NOT reproduce the paper's described pattern")
        lines.append(f"  paper check ({observed}): {verdict}")
    for name, step in summary.get("diverged_step", {}).items():
        if step is not None:
            lines.append(f"  WARNING: policy {name!r} diverged (overflow or NaN) at step "
                         f"{step}; its statistics are not finite")
    plant = summary.get("plant") or {}
    for warning in plant.get("warnings", []):
        lines.append(f"  WARNING: {warning}")
    return "\n".join(lines)


def _detected_shares(summary: dict[str, Any], name: str, start: int, stop: int) -> str:
    """The mean share of runs on each candidate over steps ``start .. stop - 1`` of an
    adaptive policy with detected changes ("predictive 73%, round-robin 27%"), or ""."""
    details = (summary.get("policy_details") or {}).get(name) or {}
    if details.get("changes") != "detected":
        return ""
    if "share_per_step" in details:
        per_step = {k: v[start:stop] for k, v in details["share_per_step"].items()}
    elif "predictive_share_per_step" in details:
        predictive = details["predictive_share_per_step"][start:stop]
        per_step = {"predictive": predictive,
                    "round-robin": [1.0 - value for value in predictive]}
    else:
        return ""
    means = {k: sum(v) / len(v) for k, v in per_step.items() if v}
    ranked = sorted((value, k) for k, value in means.items() if value > 0)[::-1]
    return ", ".join(f"{k} {100 * value:.0f}%" if value >= 0.005 else f"{k} <1%"
                     for value, k in ranked)


def _systems_text(systems: list[int]) -> str:
    if len(systems) > 2 and systems == list(range(systems[0], systems[-1] + 1)):
        return f"{systems[0]}-{systems[-1]}"
    return ", ".join(str(i) for i in systems)


def format_gusts(gusts: list[dict[str, Any]], width: int = 12) -> list[str]:
    """Console lines of a summary's ``gusts`` block (empty when there is none): per gust
    and policy the error during it and with its recovery window, the staleness and the
    recovery time."""
    lines = []
    for index, gust in enumerate(gusts):
        hit = (f"{gust['count']} systems drawn per run" if "count" in gust
               else f"systems {_systems_text(gust['systems'])}")
        mean = f", mean force {gust['mean']}" if "mean" in gust else ""
        lines.append(f"  gust {index}: steps {gust['step']}-{gust['stop'] - 1}, noise x "
                     f"{gust['scale']:g} on {hit}{mean}; stale: age > "
                     f"{gust.get('stale_age', '?')}")
        for name, stats in gust["policies"].items():
            recovered = stats["recovery_steps"]
            recovery = ("not within the horizon" if recovered is None and
                        stats["before"] is not None else
                        "-" if recovered is None else f"{recovered} steps")
            line = (f"    {name:<{width}} during {format_value(stats['mean_squared_error'])}"
                    f"   +{gust['recovery_window']} after "
                    f"{format_value(stats['with_recovery'])}   recovery {recovery}")
            if "max_age" in stats:
                line += (f"   max age {stats['max_age']}, stale "
                         f"{100 * stats['stale_share']:.1f}%")
            lines.append(line)
    return lines


def format_detection(detection: dict[str, Any]) -> list[str]:
    """Console lines of a summary's ``detection`` block (empty when there is none)."""
    if not detection:
        return []
    names = list(detection)
    block = detection[names[0]]          # the sensors' part is the same for every policy
    settings = block["settings"]
    lines = [f"  detection ({', '.join(names)}): {settings['method']}, false-alarm rate "
             f"{settings['false_alarm_rate']:g} per system-step "
             f"(calibrated by {settings['calibration']}), window {settings['window']}"
             + (f", refined at {settings['refine_window']}" if settings["refine_window"]
                else "")
             + (", provisional models at the alarm" if settings.get("provisional")
                else "")]
    for change in block["changes"]:
        delay = change["delay"]
        text = "not detected" if delay["mean"] is None else \
            f"mean delay {format_value(delay)} steps"
        lines.append(f"    change at step {change['step']} (systems "
                     f"{_systems_text(change['systems'])}): detected in "
                     f"{100 * change['detected_fraction']:.1f}% of runs (least-detected "
                     f"system {100 * change['min_detected_fraction']:.1f}%), {text}")
    windows = block["windows"]
    lines.append(f"    false alarms per 1000 system-steps "
                 f"{format_value(block['false_alarms_per_1000_system_steps'])} (on the "
                 f"model of step 0: "
                 f"{format_value(block['false_alarms_per_1000_system_steps_initial_model'])}"
                 f"); "
                 f"re-identifications {block['reidentifications']} (rescaled "
                 f"{windows['rescaled']}, refitted {windows['refitted']}, refined "
                 f"{windows['refined']}), alarms dismissed {windows['dismissed']}, "
                 f"postponed {windows['postponed']}")
    for name in names:
        announced = detection[name]["announcements"]
        wait = announced["steps_to_model"]["mean"]
        lines.append(f"    {name}: {announced['models']} models announced, "
                     f"{announced['messages']} messages in place of states "
                     f"({announced['messages_per_step']:.3f} per step), "
                     f"{announced['on_state_messages']} on state messages"
                     + (f", {wait:.1f} steps from fit to estimator on average"
                        if wait is not None else ""))
    return lines


def format_advice(report: dict[str, Any], phases: list[dict[str, Any]]) -> str:
    lines = [f"{report['scenario']}: delta = {report['delta']}, K_per = "
             f"{report['slots_periodic']}, K_pred = {report['slots_predictive']}"]
    for phase in phases:
        lines.append("")
        lines.append(f"from step {phase['start']}:")
        # Consecutive systems that print alike share one row ("0-999999"): a large fleet
        # of alike systems is one line, not a million.
        groups: list[list[Any]] = []
        measuring = any("filter_error" in row for row in phase["systems"])
        for row in phase["systems"]:
            values = (f"{row['gain']:>10.4g} {'yes' if row['assumption1'] else 'no':>5} "
                      + (f"{row['filter_error']:>10.4g} " if measuring else "") +
                      f"{row['periodic_bound']:>13.4g} "
                      f"{row['periodic_expectation_delta0']:>18.4g} "
                      f"{row['periodic_mean_delta0']:>10.4g} "
                      f"{_number(row['optimised_periodic_mean_delta0']):>10}")
            if groups and groups[-1][2] == values:
                groups[-1][1] = row["system"]
            else:
                groups.append([row["system"], row["system"], values])
        labels = [str(a) if a == b else f"{a}-{b}" for a, b, _ in groups]
        width = max([6, *map(len, labels)])
        lines.append(f"  {'system':>{width}} {'gain':>10} {'Ass.1':>5} "
                     + (f"{'tr Pbar':>10} " if measuring else "") +
                     f"{'Prop.1 bound':>13} "
                     f"{'E_per before slot':>18} {'RR mean':>10} {'OP mean':>10}")
        for label, (_, _, values) in zip(labels, groups):
            lines.append(f"  {label:>{width}} {values}")
        if measuring:
            lines.append("  (measuring sensors: tr Pbar is the sensor's own Kalman-filter "
                         "error, part of every error below; gain and Ass.1 are those of the "
                         "error the sensor knows)")
        lines.append("  (E_per before slot: exact E||e||^2 just before a round-robin slot at "
                     "delta = 0, ideal channel;")
        mean = phase["periodic_mean"]
        lines.append(f"   RR mean: exact long-run mean at delta = 0 over the "
                     f"{mean['channel']} channel, {mean['order']} order, {mean['reset']} "
                     f"reset" + (f": {mean['note']})" if "note" in mean else
                                 f"; fleet mean {mean['fleet_delta0']:.4g})"))
        optimised = phase["optimised_periodic"]
        lines.append(f"  (OP mean: exact long-run mean at delta = 0 of the optimised periodic "
                     f"schedule over the {optimised['channel']} channel, {optimised['slots']} "
                     f"slots, cycle {optimised['cycle']}, {optimised['objective']} objective"
                     + (f", {optimised['note']}" if optimised.get("note") else "") + ";")
        lines.append(f"   optimised periodic: fleet mean {_number(optimised['mean'])}, worst "
                     f"system {_number(optimised['worst'])}; round-robin (blocks) "
                     f"{optimised['objective']}: {_number(optimised['round_robin_cost'])})")
        bounds = phase["predictive_bound"]
        lines.append(f"  worst Prop. 1 bound: {phase['periodic_worst']:.4g}" if
                     phase["periodic_worst"] is not None else "  worst Prop. 1 bound: n/a")
        lines.append("  Lemma 1 bound: " + ", ".join(
            f"{k.replace('predictive_', '').replace('predictive', 'precise')} {v:.4g}"
            for k, v in bounds.items()) + "  (not a valid bound in general; see docs)")
        if phase["simulated"]:
            sim = phase["simulated"]
            for name in ("round-robin", "predictive"):
                entry = sim[name]
                lines.append(f"  simulated {name:<12} mean {format_value(entry)}, worst "
                             f"system {entry['worst_system_mean']:.4g}")
        robust = phase.get("robust")
        if robust:
            family = robust["family"]
            worst = ", ".join(f"{name} {format_value(entry)} (m = {entry['count']})"
                              for name, entry in robust["worst_case"].items())
            lines.append(f"  robust: worst case over gusts of up to {family['count_max']} "
                         f"systems, noise x {family['scale']:g} for {family['duration']} "
                         f"steps: {worst}")
            low, high = robust["bracket"]
            m_star = ("none (predictive stays below for every m)" if robust["m_star"] is None
                      else f"{robust['m_star']} [{'-' if low is None else low}, "
                           f"{'-' if high is None else high}]")
            lines.append(f"  breadth index m*({family['scale']:g}) = {m_star}: the fewest "
                         f"disturbed systems at which predictive is not below round-robin")
        lines.append("  verdict: " + ", ".join(f"{k} criterion -> {v}"
                                               for k, v in phase["verdict"].items()))
    return "\n".join(lines)


def format_breadth(report: dict[str, Any]) -> str:
    """A console table of a breadth-index report (:func:`commsched.experiments.robustness.
    breadth_index`)."""
    first, second = report["policies"]
    gust = report["gust"]
    lines = [f"{report['experiment']}: {second} against {first}, {report['systems']} "
             f"systems, {report['runs']} runs, seed {report['seed']}",
             f"  gust from step {gust['step']} for {gust['duration']} steps, window +"
             f"{gust['recovery']} steps after it; nested sets, worst first; "
             f"{report['method']}"]
    if report["exact_first"]:
        lines.append(f"  {first}: exact (delta = 0, its error is affine in the disturbed "
                     f"systems' costs); intervals use it with the paired runs")
    lines.append(f"  {'scale':>7}  {'m*':>5}  {'bracket':>12}  evaluated m")
    for entry in report["scales"]:
        m_star = "none" if entry["m_star"] is None else str(entry["m_star"])
        low, high = entry["bracket"]
        bracket = f"[{'-' if low is None else low}, {'-' if high is None else high}]"
        counts = ",".join(str(row["count"]) for row in entry["evaluations"])
        flag = "" if entry.get("consistent", True) else \
            "  (not one flip: some evaluated m disagree)"
        lines.append(f"  {entry['scale']:>7g}  {m_star:>5}  {bracket:>12}  {counts}{flag}")
    lines.append(f"  m*: the smallest m at which {second} is not significantly below "
                 f"{first} (none: below up to all {report['systems']})")
    return "\n".join(lines)
