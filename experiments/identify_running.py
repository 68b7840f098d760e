"""Running (Hamner et al. 2010, subject 02): segment parameters and the ML ground reaction.

Two runs of the `jaxbio identify` pipeline on configs/identify_running.toml (jaxbio's IK of the
markers with Setup_IK.xml after the shipped model's markers are registered on the trial, GRF of
both feet, 15 Hz low-pass on kinematics and forces, trials of 1.5 s between 0.5 and 9.5 s):

A. masses and CoM offsets from the floating-base residuals and CoM trajectories with the full
   measured GRF: residual RMS before/after and the parameter changes with their SE;
B. the medial-lateral GRF estimated from kinematics plus the measured vertical and AP forces
   only (masses/CoMs free as well), compared with the measured ML force. The hyper-parameters
   (SDs, knot spacing, priors, cutoff) are those of the synthetic study; none was tuned on this
   comparison.

The model's tracked markers are registered on their segments from the running trial itself
because the repository's registered model is missing (the shipped model fits its markers to
~8 cm RMS). With ``--opensim-ik``, both parts take OpenSim 4.6's IK of the shipped model (the
``.mot`` of ``produced_opensim46``) instead.

With ``--data DIR``, the same runs on another recording laid out as this one (another
subject or speed of the same study): ``DIR`` holds ``Setup_IK.xml`` and
``External_Loads.xml`` (which name their own marker and force files), one scaled model
(``*scaled*.osim``, in ``DIR`` or else in a folder below it) and, for ``--opensim-ik``, one
OpenSim IK result (``*_ik*.mot``, from ``produced_opensim46/`` where that exists).

    python experiments/identify_running.py [--out DIR] [--opensim-ik] [--data DIR]
"""

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

from jaxbio import cli_identify  # noqa: E402
from jaxbio.studies import atomic_output_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "opensim_hamner2010_running"


def data_overrides(folder, opensim_ik: bool = False) -> list[str]:
    """``--set`` overrides that point the running config at the recording in ``folder``.

    Raises:
        FileNotFoundError: naming ``--data``, what was looked for and what was found.
    """
    folder = Path(folder).resolve()
    if not folder.is_dir():
        raise FileNotFoundError(f"`--data`: no such folder: {folder}")

    def one(patterns, what):
        # the first pattern that matches anything must match exactly one file
        for pattern in patterns:
            found = sorted(p for p in folder.glob(pattern) if p.is_file())
            if found:
                break
        if len(found) != 1:
            raise FileNotFoundError(
                f"`--data`: expected one {what} ({' or '.join(patterns)}) in {folder}, found "
                f"{len(found)}{': ' + ', '.join(str(p) for p in found) if found else ''}"
            )
        return found[0]

    sets = []
    for key, name in (("opensim.ik_setup", "Setup_IK.xml"),
                      ("opensim.external_loads", "External_Loads.xml")):  # fmt: skip
        f = folder / name
        if not f.is_file():
            raise FileNotFoundError(f"`--data`: expected {name} in {folder}")
        sets.append(f"{key}={str(f)!r}")
    model = one(("*scaled*.osim", "**/*scaled*.osim"), "scaled model")
    sets.append(f"model.path={str(model)!r}")
    if opensim_ik:
        # OpenSim 4.6's IK of the model where there is one (as the shipped config), else the
        # study's own
        mot = one(("produced_opensim46/*_ik*.mot", "**/*_ik*.mot"), "OpenSim IK result")
        sets.append(f"opensim.coordinates={str(mot)!r}")
    return sets


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "identify_running.toml"))
    ap.add_argument("--out", default=str(ROOT / "outputs" / "identify_running"))
    ap.add_argument(
        "--opensim-ik",
        action="store_true",
        help="coordinates from OpenSim's IK of the shipped model (.mot), not jaxbio's IK",
    )
    ap.add_argument(
        "--data",
        default=None,
        help="a recording laid out as the Hamner subject 02 folder (default: that folder)",
    )
    args = ap.parse_args(argv)
    data = []
    if args.data is not None:
        try:
            data = data_overrides(args.data, args.opensim_ik)
        except FileNotFoundError as e:
            print(f"identify_running: error: {e}", file=sys.stderr)
            return 2
    elif not DATA.is_dir():
        print(f"data not found: {DATA}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()

    def say(m):
        print(f"[{time.perf_counter() - t0:6.1f} s] {m}", file=sys.stderr, flush=True)

    base_dir = Path(args.config).resolve().parent
    results = {}
    extra = [*data, 'opensim.ik_setup=""'] if args.opensim_ik else data
    for part, sets in (("A_segments", ["identify.estimate_ml=false"]), ("B_ml_force", [])):
        cfg = cli_identify.load_config(args.config, sets + extra)
        if part == "B_ml_force" and cfg["opensim"]["ik_setup"]:
            # part A's coordinates (registration and IK once): the same file part B would write
            ik = (Path(f"{args.out}_A_segments") / "ik.mot").resolve()
            cfg = cli_identify.load_config(
                args.config,
                [*sets, *extra, 'opensim.ik_setup=""', f"opensim.coordinates={str(ik)!r}"],
            )
        out = Path(f"{args.out}_{part}")
        with atomic_output_dir(out, overwrite=True) as tmp:
            results[part] = cli_identify.run(cfg, tmp, base_dir=base_dir, say=say)
        print(f"\n== {part} ({out})")
        print(cli_identify.results_table(results[part]))
    a = results["A_segments"]
    print("\nA: parameter changes (estimate - table, SE):")
    for row in a.get("estimates", []):
        if row["name"].startswith("mass"):
            print(
                f"  {row['name']:24s} {row['value']:8.3f} kg  SE {row['se']:.3f}"
                f"{'  (flagged)' if row['flagged'] else ''}"
            )
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
