"""``canconsensus design``: the Lyapunov design of the zoom schedule."""

from __future__ import annotations

import argparse
import json

import numpy as np

from canconsensus.cli.common import add_scenario_argument, scenario_from_args


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("design", help="solve the Lyapunov design: eta, psi, pi")
    add_scenario_argument(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run, quantizer=None, no_zoom=False, duration=None, states=None,
                   event_triggered=False)


def run(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    design = scenario.zoom_design
    data = design.as_dict()
    if args.json:
        print(json.dumps(data))
        return 0
    n = scenario.n_followers
    print(f"Lyapunov design for scenario {scenario.name!r} ({n} follower{'s' * (n != 1)})")
    print("eta =")
    with np.printoptions(precision=6, suppress=True, linewidth=120):
        print(design.eta)
    rows = [
        ("lambda_max(eta)", design.lambda_max_eta),
        ("lambda_min(eta)", design.lambda_min_eta),
        ("lambda_min(theta)", design.lambda_min_theta),
        ("||eta E||", design.norm_eta_E),
        ("phi_max (per unit k)", design.phi_max),
        ("a", design.a),
        ("psi (s)", design.psi),
        ("pi", design.pi),
    ]
    for name, value in rows:
        print(f"  {name:<22} {value:.12g}")
    return 0
