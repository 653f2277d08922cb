"""``report.md`` of a study run: the paper's comparison in numbers, every number from the run."""

from __future__ import annotations

import os

import scipy.stats

from helijax import evaluation, models, mpc, text
from helijax.dynamics import F_NAMES

STUDY_ROWS = {"relu-deep-multistep": "ReLU deep + multi-step fine-tune"}  # report rows that are no registered model


def title(model: str) -> str:
    """A model's name in the report's tables: its spec's ``title`` (:mod:`helijax.models`), else as given."""
    spec = models.find(model)
    return spec.title if spec is not None and spec.title else STUDY_ROWS.get(model, model)


DIVERGING = 0.05  # a base whose own rollouts leave the envelope this often is flagged
ORDER = ("linear-accel", "linear-lag", "quadratic-lag", "relu-net")
PAPER_NUMBERS = {  # Punjani & Abbeel 2015, Section V (the report's side-by-side column)
    "improvement_overall_pct": 58.0,
    "improvement_fv_z_pct": 60.0,
    "linear_accel_fv_z": 6.62,  # m/s², test RMS
    "relu_fv_z": 2.66,  # m/s², test RMS
    "ext_linear_lag_gain_fv_z_pct": 2.3,
    "init_val_rms_gaussian": 4.27,  # m/s², 5000 units
    "init_val_rms_exemplar": 2.70,  # m/s², 5000 units
    "gaussian_useless_units_pct": 56.0,
}


def _f(v, digits=2):
    return text.num(v, digits)


def _pct(new, base):
    return None if not base else 100.0 * (1.0 - new / base)


def headline(metrics: dict, paper: dict) -> list[str]:
    la, rn = metrics["linear-accel"]["rms"], metrics["relu-net"]["rms"]
    rows = [
        ("Linear Acceleration, up-down (fv_z) test RMS [m/s²]", la["fv_z"], paper["linear_accel_fv_z"]),
        ("ReLU Network, up-down (fv_z) test RMS [m/s²]", rn["fv_z"], paper["relu_fv_z"]),
        ("ReLU improvement over Linear Acceleration, up-down [%]", _pct(rn["fv_z"], la["fv_z"]),
         paper["improvement_fv_z_pct"]),
        ("ReLU improvement over Linear Acceleration, overall [%]", _pct(rn["overall"], la["overall"]),
         paper["improvement_overall_pct"]),
    ]
    out = ["| quantity | this run | paper |", "|---|---:|---:|"]
    out += [f"| {name} | {_f(ours)} | {_f(theirs)} |" for name, ours, theirs in rows]
    return out


def relu_against_mlp(metrics: dict) -> list[str]:
    """The headline's second table: the relu-net variant with the lowest 2 s attitude error beside the MLP."""
    def h(m, at):
        return ((metrics.get(m) or {}).get("rollout") or {}).get("horizons", {}).get(at)

    variants = [m for m in metrics if m.startswith("relu-net") and h(m, GOAL_HORIZON)]
    if not variants or "mlp" not in metrics or not h("mlp", GOAL_HORIZON):
        return []
    best = min(variants, key=lambda m: h(m, GOAL_HORIZON)["attitude"])
    out = ["", f"The best relu-net variant in a free run (lowest {GOAL_HORIZON} s attitude error) beside the MLP:", "",
           f"| model | one-step RMS overall | @{GOAL_HORIZON} s: pos [m] / v [m/s] / att [°] | ω @0.5 s [rad/s] |",
           "|---|---:|---:|---:|"]
    for m in (best, "mlp"):
        b, w = h(m, GOAL_HORIZON), h(m, "0.5")
        out.append(f"| {title(m)} | {_f(metrics[m]['rms']['overall'], 3)} | {_f(b['position'])} / {_f(b['v'])} / "
                   f"{_f(b['attitude'], 1)} | {_f(None if w is None else w['w'])} |")
    return out


def which_to_fly(metrics: dict, block: dict | None) -> list[str]:
    """The headline's model table: one step, the 2 s free run and MPC in the loop, one row per flown model."""
    rows = (block or {}).get("rows") or {}
    flown = [m for m in rows if rows[m].get("kind") == "model" and m in metrics]
    if not flown:
        return []
    out = ["", f"Which model to fly: one step ahead, {GOAL_HORIZON} s into a free run, and as the model of MPC in the "
           f"loop ({', '.join(block['tasks'])}, {block['seeds']} flights each; cost: geometric mean over the tasks):",
           "", f"| model | one-step RMS overall | f_v | @{GOAL_HORIZON} s: pos [m] / v [m/s] / att [°] | MPC cost | "
           "flights lost |", "|---|---:|---:|---:|---:|---:|"]
    for m in sorted(flown, key=lambda r: rows[r]["all"][0]):
        e, r = metrics[m], rows[m]
        b = (e.get("rollout") or {}).get("horizons", {}).get(GOAL_HORIZON)
        free = text.DASH if b is None else f"{_f(b['position'])} / {_f(b['v'])} / {_f(b['attitude'], 1)}"
        lost = sum(t["left_envelope"] for t in r["tasks"].values())
        total = sum(t["flights"] for t in r["tasks"].values())
        out.append(f"| {title(m)} | {_f(e['rms']['overall'], 3)} | {_f(evaluation.group_rms(e['rms']), 3)} | {free} "
                   f"| {_f(r['all'][0])} | {lost} / {total} |")
    rho = cost_free_run_spearman(metrics, block)
    if rho is not None:
        out += ["", f"Spearman rank correlation of MPC cost and {GOAL_HORIZON} s free-run attitude error over these "
                f"models: {rho:.2f}."]
    return out


def cost_free_run_spearman(metrics: dict, block: dict) -> float | None:
    """Does MPC cost rank the flown models as their free-run attitude error does? (None: fewer than 3 to rank)."""
    rows = block["rows"]
    pairs = [(rows[m]["all"][0], b["attitude"]) for m in rows if rows[m].get("kind") == "model" and m in metrics
             and (b := (metrics[m].get("rollout") or {}).get("horizons", {}).get(GOAL_HORIZON)) is not None]
    if len(pairs) < 3:
        return None
    return float(scipy.stats.spearmanr(*zip(*pairs, strict=True)).statistic)


def _horizons(metrics: dict) -> list[str]:
    rolled = [e["rollout"] for e in metrics.values() if "rollout" in e]
    return list(rolled[0]["horizons"]) if rolled else []


def scoreboard(metrics: dict) -> list[str]:
    """Every model one step ahead and in free runs, side by side: the report's and README's headline table.

    One step: overall test RMS and the mean per-component improvement over Linear Accel, over all six
    components and over f_v alone. Free run: RMS position, velocity and attitude error h seconds after each
    start (over the rollouts still inside the envelope), and the fraction that left it by the last horizon.
    """
    hs = _horizons(metrics)
    mean = evaluation.mean_improvement(metrics) if "linear-accel" in metrics else {}
    head = ["model", "one-step RMS overall", "vs Linear Accel, all six", "vs Linear Accel, f_v"]
    head += [f"@{h} s: pos [m] / v [m/s] / att [°]" for h in hs] + (["left the envelope"] if hs else [])
    out = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for m, e in metrics.items():
        imp = mean.get(m, {})
        cells = [_f(e["rms"]["overall"], 3), f"{_f(imp.get('all_six'), 1)} %", f"{_f(imp.get('f_v'), 1)} %"]
        roll = e.get("rollout")
        for h in hs:
            b = (roll or {}).get("horizons", {}).get(h)
            cells.append(text.DASH if b is None else f"{_f(b['position'])} / {_f(b['v'])} / {_f(b['attitude'], 1)}")
        if hs:
            cells.append(text.num(None if roll is None else roll["divergence"]["fraction"], 1, " %", 100))
        out.append(f"| {title(m)} | " + " | ".join(cells) + " |")
    return out


GOAL_HORIZON = "2"  # s, the horizon of the rollout goal (issue 21): attitude error there


def rollout_goal(metrics: dict) -> list[str]:
    """The free-run goal in one line each: the best helijax model's attitude error at 2 s against Linear Accel's
    (at most half) and the MLP's (no worse), and the fine-tuned relu-net against the MLP."""
    def att(m):
        b = metrics.get(m, {}).get("rollout", {}).get("horizons", {}).get(GOAL_HORIZON)
        return None if b is None else b["attitude"]

    ours = {m: att(m) for m in metrics if m not in ("mlp", "linear-accel") and att(m) is not None}
    if not ours or att("linear-accel") is None or att("mlp") is None:
        return []
    best = min(ours, key=ours.get)
    la, mlp = att("linear-accel"), att("mlp")
    yes = lambda b: "yes" if b else "**no**"  # noqa: E731
    out = [f"- Attitude error {GOAL_HORIZON} s into a free run: the best helijax model, {title(best)}, "
           f"{_f(ours[best], 1)}° against Linear Accel's {_f(la, 1)}° (at most half: {yes(ours[best] <= la / 2)}) and "
           f"the MLP's {_f(mlp, 1)}° (no worse: {yes(ours[best] <= mlp)})."]
    for m in ("relu-net", "relu-net-ms"):
        if m in ours:
            out.append(f"- {title(m)}: {_f(ours[m], 1)}° (no worse than the MLP: {yes(ours[m] <= mlp)}).")
    return out


def ordering(metrics: dict) -> list[str]:
    """Does LinearAccel > LinearLag > QuadraticLag > ReLU hold in up-down RMS, overall and per maneuver?"""
    if not all(m in metrics for m in ORDER):
        return []
    vals = [metrics[m]["rms"]["fv_z"] for m in ORDER]
    holds = all(a > b for a, b in zip(vals, vals[1:], strict=False))
    mans = sorted(set.intersection(*(set(metrics[m]["per_maneuver"]) for m in ORDER)))
    ok = [m for m in mans if all(metrics[a]["per_maneuver"][m]["fv_z"] > metrics[b]["per_maneuver"][m]["fv_z"]
                                 for a, b in zip(ORDER, ORDER[1:], strict=False))]
    relu_best = [m for m in mans if metrics["relu-net"]["per_maneuver"][m]["fv_z"]
                 == min(metrics[x]["per_maneuver"][m]["fv_z"] for x in ORDER)]
    broken = [m for m in mans if m not in ok]
    return [
        f"- Up-down ordering Linear Accel > Linear Lag > Quadratic Lag > ReLU over all test parts: "
        f"**{'holds' if holds else 'does not hold'}** ({' > '.join(_f(v) for v in vals)} m/s²).",
        f"- It holds on {len(ok)} of {len(mans)} maneuvers; ReLU has the lowest up-down RMS on "
        f"{len(relu_best)} of {len(mans)}."
        + (f" Where the full ordering breaks: {', '.join(broken)}." if broken else ""),
    ]


def component_table(metrics: dict) -> list[str]:
    imp = evaluation.improvement_over(metrics) if "linear-accel" in metrics else {}
    head = "| model | " + " | ".join(F_NAMES) + " | overall | vs Linear Accel (overall) | vs Linear Accel (fv_z) |"
    out = [head, "|---" * (len(F_NAMES) + 4) + "|"]
    for m, e in metrics.items():
        r = e["rms"]
        out.append(f"| {title(m)} | " + " | ".join(_f(r[c], 3) for c in F_NAMES)
                   + f" | {_f(r['overall'], 3)} | {_f(imp.get(m, {}).get('overall'), 1)} % "
                   f"| {_f(imp.get(m, {}).get('fv_z'), 1)} % |")
    return out


def ablations(metrics: dict, summary: dict, paper: dict) -> list[str]:
    out = []
    if "linear-lag-states" in metrics:
        gain = _pct(metrics["linear-lag-states"]["rms"]["fv_z"], metrics["linear-lag"]["rms"]["fv_z"])
        out.append(f"- Extended Linear Lag (past states too) vs Linear Lag, up-down test RMS: {_f(gain, 1)} % better "
                   f"(paper: {paper['ext_linear_lag_gain_fv_z_pct']} %). ReLU vs Linear Lag: "
                   f"{_f(_pct(metrics['relu-net']['rms']['fv_z'], metrics['linear-lag']['rms']['fv_z']), 1)} %.")
    return out + ["", *init_ablation(summary["ablation"], paper)]


def init_ablation(ab: dict, paper: dict) -> list[str]:
    """Section V-C as the paper ran it: raw inputs, SGD with momentum, each init at its own stable rate."""
    out = [f"Initialisation (Section V-C) as the paper ran it: raw inputs p_t, the paper recipe (SGD, momentum "
           f"0.95), N = {ab['hidden_units']} per head, {ab['steps']} steps. Each init trains at its own largest "
           f"stable rate (from {ab['start_fraction']:g} × the heavy-ball stability edge 2(1 + μ)/λ_max, λ_max the "
           f"output layer's curvature at init, backing off {1 / ab['backoff']:g}× while the run blows up: the "
           "curvature grows with the output weights) and both at the recipe's shared rate "
           f"{ab['shared_learning_rate']:.3g}. Activity is measured on the raw windows the net trains on; the windows "
           f"sit far from the origin: |mean p|² / tr Cov p = {ab['offset_ratio']:.3g}.", "",
           "| init | rate | learning rate (× edge at init) | blew up at | validation RMS overall | validation RMS fv_z "
           "[m/s²] | curvature λ_max at init | units always on/off at init | activity range at init |",
           "|---|---|---:|---|---:|---:|---:|---:|---:|"]
    for arm in ab["arms"]:
        a = ab[arm["init"]]
        act = (f"{100 * arm['activity_min']:.1f}–{100 * arm['activity_max']:.1f} %" if "activity_min" in arm
               else text.DASH)
        val = _f(arm["val_rms"], 3) if arm.get("val_rms") is not None else f"diverged ({arm.get('diverged', '')})"
        blown = ", ".join(f"{r:.3g}" for r in arm.get("blown_up_at", [])) or text.DASH
        frac = f" ({arm['fraction_of_edge']:.3g})" if "fraction_of_edge" in arm else ""
        out.append(f"| {arm['init']} | {arm['rate']} | {arm['learning_rate']:.3g}{frac} | {blown} | {val} "
                   f"| {_f(arm['val_rms_fv_z'], 3)} | {a['curvature']:.3g} | {_f(a['useless_units_pct'], 1)} % "
                   f"| {act} |")
    edge = ab["exemplar"]["stability_edge"]
    out += ["", f"The learning rate: with exemplar units the stable rate is set by the output layer's curvature "
            f"(λ_max = {ab['exemplar']['curvature']:.3g} here, against {ab['gaussian']['curvature']:.3g} for "
            f"gaussian units: a shared rate favours one init by construction). The paper's 1e-8 sits at "
            f"{100 * ab['paper_rate_fraction_of_edge']:.0f} % of this edge ({edge:.3g}); the paper recipe uses the "
            "largest stable power of ten, 1e-9 (at the paper's N = 2500 the edge is lower still).",
            "", f"Paper (5000 units): validation {paper['init_val_rms_gaussian']} (gaussian) vs "
            f"{paper['init_val_rms_exemplar']} m/s² (exemplar); {paper['gaussian_useless_units_pct']} % of "
            "gaussian units useless, exemplar units active on 5–60 % of the training set."]
    return out


def history_table(hist: dict) -> list[str]:
    """The no-history ablation: how much of the ReLU's up-down gain needs the window of past samples."""
    if not hist:
        return []
    arms = hist["arms"]
    la = hist["linear-accel"]
    names = list(arms)
    out = [f"Three relu-net arms, same recipe and base (Quadratic Lag), N = {hist['hidden_units']}, "
           f"{hist['steps']} steps, scored on the same test examples. History share = (B − A) / (Linear Accel − A) "
           "in RMS: the part of the gain over Linear Accel that the window of past samples brings.", "",
           "| maneuver | Linear Accel fv_z | " + " | ".join(f"{n} fv_z" for n in names) + " | history share |",
           "|---" * (len(names) + 3) + "|"]
    shares = hist["history_share_per_maneuver"]
    for m in sorted(shares):
        cells = [_f(la["per_maneuver"][m]["fv_z"])] + [_f(arms[n]["per_maneuver"].get(m, {}).get("fv_z"))
                                                      for n in names]
        out.append(f"| {m} | " + " | ".join(cells) + f" | {_share(shares[m])} |")
    cells = [_f(la["rms"]["fv_z"])] + [_f(arms[n]["rms"]["fv_z"]) for n in names]
    out.append("| **all** | " + " | ".join(cells) + f" | **{_share(hist['history_share']['fv_z'])}** |")
    out += ["", f"Over all six components (overall RMS) the history share is "
                f"{_share(hist['history_share']['overall'])}."]
    return out


def _share(x) -> str:
    return text.num(x, 0, " %", 100)


def improvement_split(metrics: dict, extrapolation: dict | None) -> list[str]:
    """Improvement over Linear Accel on f_v alone and on f_ω alone, next to overall, and the trivial f_ω row."""
    if "linear-accel" not in metrics:
        return []

    def group_rms(entry, names):
        return (sum(entry["rms"][n] ** 2 for n in names) / len(names)) ** 0.5

    fv, fw = F_NAMES[:3], F_NAMES[3:]
    la = metrics["linear-accel"]
    out = ["| model | f_v RMS [m/s²] | vs Linear Accel, f_v | f_ω RMS [rad/s²] | vs Linear Accel, f_ω | "
           "vs Linear Accel, overall |", "|---|---:|---:|---:|---:|---:|"]
    for m, e in metrics.items():
        v, w = group_rms(e, fv), group_rms(e, fw)
        overall = _pct(e["rms"]["overall"], la["rms"]["overall"])
        out.append(f"| {title(m)} | {_f(v, 3)} | {_f(_pct(v, group_rms(la, fv)), 1)} % | {_f(w, 3)} | "
                   f"{_f(_pct(w, group_rms(la, fw)), 1)} % | {_f(overall, 1)} % |")
    if extrapolation and extrapolation.get("rms"):
        w = (sum(x**2 for x in extrapolation["rms"].values()) / 3) ** 0.5
        out.append(f"| *reference: OLS of ω̇ on the last {extrapolation['lags']} ω samples of its axis* | – | – | "
                   f"{_f(w, 3)} | {_f(_pct(w, group_rms(la, fw)), 1)} % | – |")
    return out


def sweep_table(summary: dict) -> list[str]:
    out = ["| N | steps | train RMS overall | validation RMS overall | time [s] |", "|---:|---:|---:|---:|---:|"]
    out += [f"| {r['hidden_units']} | {r['steps']} | {_f(r['train_rms'], 3)} | {_f(r['val_rms'], 3)} "
            f"| {r['seconds']:.0f} |" for r in summary["sweep"]]
    return out


def rollout_table(metrics: dict) -> list[str]:
    models = [m for m, e in metrics.items() if "rollout" in e]
    if not models:
        return []
    hs = list(metrics[models[0]]["rollout"]["horizons"])
    out = ["| model | " + " | ".join(f"v @{h}s [m/s] | ω @{h}s [rad/s] | att @{h}s [deg] | pos @{h}s [m]" for h in hs)
           + " | left the envelope |", "|---" * (1 + 4 * len(hs) + 1) + "|"]
    for m in models:
        r = metrics[m]["rollout"]
        cells = []
        for h in hs:
            b = r["horizons"].get(h)
            cells += [text.DASH] * 4 if b is None else [_f(b["v"]), _f(b["w"]), _f(b["attitude"], 1), _f(b["position"])]
        d = r["divergence"]
        out.append(f"| {title(m)} | " + " | ".join(cells)
                   + f" | {d['count']} / {r['num_rollouts']} ({100 * d['fraction']:.1f} %) |")
    return out


def base_lines(metrics: dict, base: dict | None) -> list[str]:
    """relu-net's frozen base per component, and a flag for a member that wins one-step but diverges in rollouts."""
    if not base:
        return []
    comps = ", ".join(f"{c} {m}" for c, m in base["components"].items())
    choice = base.get("choice")
    rule = base.get("rule")
    out = ([f"- relu-net's frozen base (Eq. 6), chosen per component on validation"
            f"{f' by {rule}' if rule else ''}: {comps}."] if not choice else base_choice_lines(choice))
    for m in base["members"]:
        roll = metrics.get(m, {}).get("rollout")
        if roll and roll["divergence"]["fraction"] > DIVERGING:
            out.append(f"- **Flag:** {title(m)} is part of the base (it wins one-step on validation) but "
                       f"{roll['divergence']['count']} of its {roll['num_rollouts']} own rollouts leave the envelope; "
                       "relu-net's rollouts above show whether the net inherits that.")
    return out


def base_choice_lines(choice: dict) -> list[str]:
    """``--base auto``: per component, the base it got and the two validation scores that chose it."""
    ref = choice["one_step_choice"]
    out = ["relu-net's frozen base (Eq. 6), chosen per component on validation one step ahead *and* in free runs "
           "(`helijax.models.base_choice`): state noise α is the std of the noise on every v, ω of the window, as a "
           "fraction of that channel's std, that the fit expects (0: plain least squares).", "",
           "| component | base | α | one-step val RMS | the one-step choice | its one-step val RMS |",
           "|---|---|---:|---:|---|---:|"]
    for c, name in enumerate(F_NAMES):
        out.append(f"| {name} | {choice['components'][c]} | {choice['state_noise'][c]:g} | "
                   f"{_f(choice['val_rms'][c], 3)} | {ref['components'][c]} | {_f(ref['val_rms'][c], 3)} |")
    hs = list(choice["val_free_run"]["attitude"])
    out += ["", "| the base alone, validation free run | " + " | ".join(f"@{h} s: pos [m] / v [m/s] / att [°] / "
                                                                      f"ω [rad/s]" for h in hs) + " |",
            "|---|" + "---:|" * len(hs)]
    for label, fr in (("chosen", choice["val_free_run"]), ("one-step choice", ref["val_free_run"])):
        out.append(f"| {label} | " + " | ".join(f"{_f(fr['position'][h])} / {_f(fr['v'][h])} / "
                                                f"{_f(fr['attitude'][h], 1)} / {_f(fr['w'][h])}" for h in hs) + " |")
    out += ["", f"Score J of the chosen base against the one-step choice (0): {choice['score']:.3f} (weighted mean "
            "log ratio of one-step and free-run errors; lower is better).", ""]
    return out


def _scoreboard_section(metrics: dict) -> list[str]:
    if not _horizons(metrics):
        return []
    return ["### One step ahead and in free runs, every model", "",
            "One step: the paper's score (Eq. 2), overall RMS and the mean per-component improvement over Linear "
            "Accel, on all six components and on f_v alone (f_ω is mostly numerical differentiation of the window's "
            "ω). Free run: Eq. 1 integrated with the model's own f from a logged start and window, logged controls; "
            "RMS error h seconds in, over the rollouts still inside the envelope.", *envelope_words(metrics), "",
            *scoreboard(metrics), "", *rollout_goal(metrics), ""]


def envelope_words(metrics: dict) -> list[str]:
    """The rollouts' envelope in one sentence (from the data: the run's training split)."""
    env = next((e["rollout"]["divergence"].get("envelope") for e in metrics.values() if "rollout" in e), None)
    if not env:
        return []
    return [f"A rollout has left the envelope (and is stopped there) once |v| > {_f(env['max_speed'], 1)} m/s or "
            f"|ω| > {_f(env['max_rate'], 1)} rad/s: unless the config fixes it, a multiple "
            "(`rollout.envelope_multiple`, 2 by default) of the training split's largest |v| and |ω| "
            "(`helijax.rollout.data_envelope`)."]


def fine_tune_lines(summary: dict) -> list[str]:
    """What relu-net's K-step fine-tune did: its stages, wall time, validation score and which model was kept."""
    ms = (summary.get("extensions") or {}).get("relu-net-ms")
    if not ms:
        return []
    cfg = ms["config"]
    ks = " → ".join(str(k) for k in (cfg["curriculum"] or [cfg["rollout_steps"]]))
    score = ms["best_val_score"][0] if ms.get("best_val_score") else None
    what = "η heads and its base's coefficients" if cfg.get("training") == "joint" else "η heads"
    return [f"- {title('relu-net-ms')}: the relu-net above, its {what} trained through their own rollouts "
            f"(K_r = {ks} samples, {cfg['steps']} Adam steps of {cfg['batch_size']} rollouts each, learning rate "
            f"{cfg['learning_rate']:g}), {ms['seconds']:.0f} s. Validation score (rollouts and one step, each over "
            f"the one-step start's; the start scores 1): {_f(score, 3)}; saved: {ms['kept']}."]


def guard_lines(guard: dict) -> list[str]:
    """What keeps each model's controller inside its training data (`helijax.mpc.guards`), as a sentence."""
    parts = []
    if guard.get("stick_rate"):
        q = guard.get("rate_quantile", 1.0)
        parts.append("each stick's |u̇| at most its " + ("largest" if q >= 1.0 else f"{q:g} quantile") + " there")
    if guard.get("sticks") == "data":
        parts.append("each stick within its range there")
    if guard.get("clamp_inputs"):
        parts.append("the model reading every window feature clipped to its range there")
    words = "; ".join(parts) if parts else "none (the stick box [−1, 1] only)"
    return [f"Guard, from each model's training split: {words} (`mpc.guard`, `helijax.mpc.guards`). The last "
            "column is the share of control steps with some |u̇| above the largest of the model's data.", ""]


def free_run_training_lines(config: dict) -> list[str]:
    """How the MLP and relu-deep were trained for the free run (issue 33's "same treatment"), when they were."""
    out = []
    alpha = (config.get("mlp") or {}).get("state_noise") or 0.0
    if alpha > 0:
        out.append(f"- {title('mlp')}: trained on windows whose every v, ω carries Gaussian noise of {alpha:g} × "
                   "that channel's std on train (targets unchanged; `mlp.state_noise`, chosen on validation).")
    base = (config.get("deep") or {}).get("base", "quadratic-lag")
    if base != "quadratic-lag":
        out.append(f"- {title('relu-deep')} and its multi-step fine-tune: η on the `{base}` base "
                   f"(`deep.base`), the closed-form base relu-net's `--base {base}` gets.")
    return out


def _budget_words(choice) -> str:
    """How a budgeted relu-net chose its N and steps, for the report's first line ('' when it had no budget)."""
    plan = (choice or {}).get("budget")
    if not plan:
        return ""
    lam = sorted(set(plan["lam"]))
    budget = "wall-clock budget" if plan.get("budget") == "time" else "work budget"
    words = (f", chosen within its {budget} on validation from the affordable N {list(plan['ridge_counts'])}, "
             f"ridge λ {', '.join(f'{v:g}' for v in lam)}")
    if plan.get("matmul_dtype"):
        words += f"; {plan['matmul_dtype']} matmuls (the recipe's setting)"
    return words


def stage_table(summary: dict) -> list[str]:
    """Each stage of the run: reused from the stage store, ran (and stored), or not stored; its wall time."""
    where = f"`{summary['store']}`" if summary.get("store") else "none (`--no-store`: every stage ran)"
    lines = ["## Wall time per stage", "", f"Stage store: {where}. A reused stage was read from it "
             "(the time it took to compute then in brackets); one that ran was computed and stored.", "",
             "| stage | what | this run | seconds |", "|---|---|---|---:|"]
    for r in summary["stages"]:
        then = f" ({r['computed_s']:.1f})" if r["status"] == "reused" and r.get("computed_s") is not None else ""
        lines.append(f"| {r['name']} | {r['label']} | {r['status']} | {r['seconds']:.1f}{then} |")
    lines.append(f"| **total** | | | **{sum(r['seconds'] for r in summary['stages']):.1f}** |")
    return lines


def write_report(run_dir: str, metrics: dict, summary: dict) -> str:
    """Write ``run_dir/report.md`` from the run's metrics and study summary; returns its path."""
    paper = PAPER_NUMBERS
    cfg = summary["config"]
    protocol = cfg["protocol"]
    figs = {k: os.path.basename(v) for k, v in summary["figures"].items()}
    lines = [
        f"# helijax study: {cfg['name']} config, seed {summary['seed']}",
        "",
        f"Data: `{summary['data']}` — {summary['num_parts']} parts; split by part "
        f"{summary['split_parts']} ({summary['split_examples']} examples); {summary['dropped_parts']} parts "
        f"too short for H dropped. {protocol['rate_hz']:g} Hz, H = {protocol['horizon_s']:g} s. ReLU recipe "
        f"`{summary['recipe']['name']}` ({summary['recipe']['steps']} steps, N = {summary['recipe']['hidden_units']}"
        f"{_budget_words(summary.get('relu_choice'))}). "
        f"Device: {summary['device']}. Maneuver labels are used for reporting only.",
        "",
        "## Headline (test split)",
        "",
        *headline(metrics, paper),
        *relu_against_mlp(metrics),
        *which_to_fly(metrics, summary.get("mpc")),
        "",
        *_scoreboard_section(metrics),
        *ordering(metrics),
        "",
        "## Test RMS per component (fv: m/s², fw: rad/s²)",
        "",
        *component_table(metrics),
        "",
        f"![Fig. 5]({figs.get('fig5', '')})",
        "",
        f"![Fig. 5 components]({figs.get('fig5_components', '')})",
        "",
        f"![Fig. 3]({figs.get('fig3', '')})",
        "",
        f"![Fig. 3, every maneuver]({figs.get('fig3_gallery', '')})",
        "",
        "## Where the gain comes from",
        "",
        "Improvement on the linear (f_v) and angular (f_ω) accelerations separately (test split). The reference "
        "row is numerical differentiation alone: what any model that sees past ω can get on f_ω.",
        "",
        *improvement_split(metrics, summary.get("omega_extrapolation")),
        "",
        "### No-history ablation (test split)",
        "",
        *history_table(summary.get("history_ablation")),
        "",
        "## Ablations",
        "",
        *ablations(metrics, summary, paper),
        "",
        f"![Fig. 4]({figs.get('fig4', '')})",
        "",
        "## Hidden units (Fig. 6)",
        "",
        *sweep_table(summary),
        "",
        f"![Fig. 6]({figs.get('fig6', '')})",
        "",
        f"![Fig. 7]({figs.get('fig7', '')})",
        "",
    ]
    roll = rollout_table(metrics)
    if roll:
        lines += ["## Beyond the paper: multi-step rollouts (test split)", "",
                  "RMS state error h seconds after each start, over rollouts still inside the envelope; "
                  "a rollout that leaves it is stopped and counted as diverged.", "", *roll, "",
                  *base_lines(metrics, summary.get("relu_base")), *fine_tune_lines(summary),
                  *free_run_training_lines(cfg), ""]
        lines += [f"![rollout {q}]({figs[k]})" for q, k in (("v", "rollout_v"), ("attitude", "rollout_attitude"))
                  if k in figs]
        lines.append("")
    if summary.get("mpc"):
        block = summary["mpc"]
        lines += ["## Beyond the paper: MPC in the loop", "",
                  f"A receding-horizon controller (gradient shooting through each model's rollout, `helijax.mpc`) "
                  f"steers the simulator itself, hidden states and gusts included, on {', '.join(block['tasks'])}; "
                  f"{block['seeds']} flights per task from seed {block['seed']}, seeing the onboard EKF's "
                  "estimate. Each cell is the mean over the flights with its 95 % interval over seeds; a flight "
                  "that leaves the envelope is frozen there and keeps scoring ('left' counts them). The ideal row "
                  "plans with "
                  "the simulator's own dynamics and true hidden states (an oracle), less the servo deadbands and "
                  "linkage backlash, whose zero gradient would stall gradient shooting.", "",
                  *guard_lines(cfg.get("mpc", {}).get("guard") or {}),
                  *mpc.mpc_table(block), "", *mpc.ranking_lines(block), "", f"![MPC]({figs.get('mpc', '')})", ""]
    runs = summary.get("runs", {})
    if runs:
        lines += ["## Fitted models", "", "Every model of this report is a loadable run (`helijax evaluate`, "
                  "`helijax rollout`, `helijax.load_model`):", ""]
        lines += [f"- {title(m)}: `runs/{os.path.basename(p)}`" for m, p in runs.items()]
        lines.append("")
    lines += ["## Per maneuver", "", evaluation.markdown_table(metrics), *stage_table(summary)]
    path = os.path.join(run_dir, "report.md")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path
