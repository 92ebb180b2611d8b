"""A loss-rate loop over fleets: one short merge2 fleet episode per loss rate, through ROS.

    .venv/bin/python examples/loss_loop.py [--rates 0,0.5] [--horizon 150] [--out runs/loss_loop]

(The `__main__` guard is needed: the fleet starts its controllers from a fork server, which
imports this script again.)
"""

import argparse

from fleet_launch import Fleet


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", default="0,0.5")
    ap.add_argument("--horizon", type=int, default=150)
    ap.add_argument("--out", default="runs/loss_loop")
    args = ap.parse_args()
    for loss in [float(r) for r in args.rates.split(",")]:
        with Fleet(scenario="merge2", pool=8, horizon=args.horizon, seed=3, loss=loss,
                   out=f"{args.out}/loss_{loss}") as fleet:
            res = fleet.results()
        print(f"loss {loss:.1f}: delivered {res['delivered_ratio']:.2f}, outflow {res['outflow_veh_per_hour']:.0f} "
              f"veh/h, system speed {res['system_mean_speed']:.2f} m/s, commands {res['commands_applied']}")


if __name__ == "__main__":
    main()
