#!/usr/bin/env python3
"""Mutation testing of the pure math core ``daif_mav/core`` with mutmut 3 (a tool: not a test,
not run in CI).

    python devtools/mutation.py                                   # models,free_energy,paths,registry
    python devtools/mutation.py --modules controllers,predictor   # any module under daif_mav/core
    python devtools/mutation.py --modules all --json out/mutation.json
    python devtools/mutation.py --report-only                     # re-read the last run's results

What it does:

* mutmut copies the package into ``mutants/`` (gitignored) and puts every mutant of the chosen
  modules behind a trampoline; only the chosen modules are mutated (``only_mutate``), the rest of
  ``daif_mav`` is copied as is. ``daif_mav.sim``, which setuptools maps from the repo's ``sim/``,
  is linked into ``mutants/daif_mav/sim`` so the tests import it whichever way daif_mav is installed.
* The tests are the core suite (tests/core/, and the closed loops of tests/sim/test_closed_loop.py),
  minus ``--deselect``ed ones: by default the ones that run
  ``daif-mav paper`` in a subprocess (they reach no function in mutmut's process) and the slowest
  redundant ones (DEFAULT_DESELECT below), so that a survivor costs ~10 s of tests rather than ~50.
  mutmut first runs them once with every function traced, maps each test to the functions it
  calls, and then runs each mutant against only the tests that reach its function, fastest first,
  stopping at the first failure. Tests that only start a subprocess reach no function and so never
  run against a mutant.
* A fresh run (the default) deletes ``mutants/`` first: mutmut caches verdicts per function and
  would not re-test a survivor after tests were added. ``--reuse`` keeps the cache and re-tests
  only the mutants that were not killed (a test file added under the same --tests globs is traced
  as new tests; changing --tests or --deselect, or a module's source, re-tests what it affects).
* Then it prints per module and in total: mutants, killed, survived, timeouts, kill rate, and the
  survivors (module, function, diff) for a human to judge. Survivors listed in
  ``devtools/mutation_equivalent.json`` (``--equivalent``) are marked with the reason given there: the
  ones of kind "equivalent" leave the denominator of the "non-equiv" kill rate, others (kind
  "constant": a default argument's value, deliberately not pinned by a test) are only labelled.
  An entry also holds the mutated line, so an entry whose function has changed since is reported as
  stale instead of being applied. ``--json FILE`` writes the same as JSON.

Kill rate = (killed + timeouts) / (mutants - skipped - not checked): "no tests" (no test reaches
the function) and "suspicious" mutants count as not killed. Results of the last run are in
devtools/mutation_results.md.

Runs niced (``--nice``, default 10) with ``--max-children`` workers (default 2). Needs mutmut 3.8
(``pip install mutmut==3.8.1``); it drives mutmut's ``run`` in-process, with this file's
configuration in place of a ``[tool.mutmut]`` table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORE = Path("daif_mav") / "core"
DEFAULT_MODULES = ("models", "free_energy", "paths", "registry")
DEFAULT_TESTS = ("tests/core/test_*.py", "tests/sim/test_closed_loop.py")
# prefixes of test node ids left out by default (--deselect '' keeps them all):
DEFAULT_DESELECT = (
    # `daif-mav paper` in a subprocess: it reaches no function in mutmut's process (so it would
    # never run against a mutant) and, importing the trampolined copy outside mutmut, fails there
    "tests/sim/test_closed_loop.py::test_paper_command",
    # the first tracked sample's latency, in a fresh process (the same reason)
    "tests/core/test_compiled.py::test_the_first_tracked_sample_is_not_an_outlier",
    # the slowest, and redundant for the core: 8 full paper runs through the batch simulator
    # (8 s of the suite's 27; daif/daif+ closed loops are flown by the tests left in) ...
    "tests/core/test_daif_plus.py::test_issue_targets_in_the_paper_scenario",
    # ... the paper-line check at the delays between 0.1 and 0.5 s, which stay in
    "tests/sim/test_closed_loop.py::test_daif_stays_bounded_and_tracks_the_paper_line[0.2]",
    "tests/sim/test_closed_loop.py::test_daif_stays_bounded_and_tracks_the_paper_line[0.3]",
    "tests/sim/test_closed_loop.py::test_daif_stays_bounded_and_tracks_the_paper_line[0.4]",
    # ... and the simulator's seeding (three 4 s runs)
    "tests/sim/test_closed_loop.py::test_simulation_is_deterministic_and_seeded",
)
EQUIVALENT_FILE = Path("devtools") / "mutation_equivalent.json"
MUTMUT_VERSION = "3.8"

# mutmut's exit-code verdicts, folded into the columns reported here
KILLED, SURVIVED, TIMEOUT, NO_TESTS, SUSPICIOUS, SKIPPED, NOT_CHECKED = (
    "killed", "survived", "timeout", "no tests", "suspicious", "skipped", "not checked")
NOT_KILLED = (SURVIVED, NO_TESTS, SUSPICIOUS)


# --- choosing modules and tests ---------------------------------------------------------------
def core_modules() -> list[str]:
    return sorted(p.stem for p in (ROOT / CORE).glob("*.py") if p.stem != "__init__")


def resolve_modules(spec: str) -> list[Path]:
    """``models,free_energy`` or ``all`` -> [daif_mav/core/models.py, ...] (relative to ROOT)."""
    known = core_modules()
    names = known if spec.strip() == "all" else [s.strip().removesuffix(".py") for s in spec.split(",") if s.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise SystemExit(f"--modules: unknown module(s) {', '.join(unknown) or '(none given)'}; "
                         f"choose from {', '.join(known)} or 'all'")
    return [CORE / f"{n}.py" for n in dict.fromkeys(names)]


def resolve_tests(patterns: list[str]) -> list[str]:
    files: list[str] = []
    for pat in patterns:
        hits = sorted(str(p.relative_to(ROOT)) for p in ROOT.glob(pat)) if any(c in pat for c in "*?[") else [pat]
        if not hits or not all((ROOT / h).exists() for h in hits):
            raise SystemExit(f"--tests: nothing matches {pat!r}")
        files += hits
    return list(dict.fromkeys(files))


def mutmut_overrides(modules: list[Path], tests: list[str], deselect: list[str]) -> dict:
    """The [tool.mutmut] configuration this run uses (it wins over one in pyproject.toml)."""
    selection = list(tests)
    for node in deselect:
        selection += ["--deselect", node]
    return {
        "source_paths": ["daif_mav"],
        "only_mutate": [str(m) for m in modules],
        "pytest_add_cli_args_test_selection": selection,
        # one process per mutant (mutmut forks its own workers): no xdist, no cache writes
        "pytest_add_cli_args": ["-p", "no:xdist", "-p", "no:cacheprovider"],
        "also_copy": [],
        # verdicts are re-computed from scratch on a fresh run; a stale cache only warns
        "on_dependency_change": "warn",
        # ... and not about this tool's own files (the equivalents list changes with every review)
        "cache_invalidation_exclude": ["devtools/*"],
    }


def install_config(overrides: dict, selection_id: str | None = None) -> None:
    """Make mutmut read ``overrides`` before pyproject.toml's [tool.mutmut] (if any).

    mutmut resets every cached verdict when its test selection changes; the selection here is the
    list of files the globs matched, which changes whenever a test file is added. With
    ``selection_id`` (the globs and deselections as given) standing for it in the cache's
    fingerprint, a new test file is picked up as new tests instead (killed mutants stay killed:
    tests were only added), and only a change of --tests or --deselect starts over."""
    import hashlib

    import mutmut.configuration as mc

    base_reader = mc._config_reader

    def reader():
        base = base_reader()
        return lambda key, default: overrides[key] if key in overrides else base(key, default)

    mc._config_reader = reader
    mc.reset_config()
    if selection_id is not None and not getattr(mc.Config, "_daif_fingerprint", False):
        original = mc.Config.config_fingerprint

        def config_fingerprint(self):
            fp = original(self)
            fp["test_selection"] = hashlib.sha256(selection_id.encode()).hexdigest()[:12]
            return fp

        mc.Config.config_fingerprint = config_fingerprint
        mc.Config._daif_fingerprint = True


def link_mapped_packages() -> None:
    """``daif_mav.X`` packages that setuptools maps from another folder (package-dir in
    pyproject.toml, e.g. daif_mav.sim = sim) are linked into mutants/daif_mav/X: mutmut only
    copies daif_mav/, and the mutated daif_mav/ must find them beside it."""
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    mapping = data.get("tool", {}).get("setuptools", {}).get("package-dir", {})
    for name, folder in mapping.items():
        parts = name.split(".")
        if parts[0] != "daif_mav" or len(parts) < 2 or not folder:
            continue
        link = Path("mutants").joinpath(*parts)
        target = (ROOT / folder).resolve()
        if link.is_symlink() or link.exists():
            continue
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(target, target_is_directory=True)


# --- running ----------------------------------------------------------------------------------
def quiet_progress(every_s: float = 30.0) -> None:
    """Off a terminal, mutmut's spinner (a line redrawn with \\r ten times a second) becomes a
    progress line every ``every_s`` seconds."""
    import time

    import mutmut.__main__ as mm
    import mutmut.stats as ms

    last = [0.0]

    def print_status(s: str, *, force_output: bool = False) -> None:
        now = time.monotonic()
        if force_output or ("/" in s and now - last[0] >= every_s):
            last[0] = now
            sys.__stdout__.write(f"  {s.strip()}\n")
            sys.__stdout__.flush()

    mm.print_status = ms.print_status = print_status


def run_mutmut(max_children: int, mutant_names: list[str]) -> int:
    from mutmut.__main__ import _run

    if not sys.__stdout__.isatty():
        quiet_progress()
    try:
        _run(mutant_names, max_children)
    except SystemExit as e:  # mutmut exits on a failed clean run, no covering tests, ...
        code = e.code if isinstance(e.code, int) else 1
        if code:
            print(f"mutmut stopped with exit code {code}", file=sys.stderr)
        return code
    finally:
        sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    return 0


def forget_not_killed(modules: list[Path]) -> int:
    """For --reuse: clear the verdict of every mutant of ``modules`` that was not killed, so that
    mutmut, which runs only mutants without a verdict, re-tests exactly those (plus whatever its
    own cache invalidation clears: functions whose source changed, or everything when the test
    selection changed)."""
    from mutmut.mutation.data import SourceFileMutationData
    from mutmut.stats import status_by_exit_code

    count = 0
    for path in modules:
        m = SourceFileMutationData(path=path)
        m.load()
        keys = [k for k, v in m.exit_code_by_key.items()
                if v is not None and status_by_exit_code[v] not in (KILLED, TIMEOUT)]
        for k in keys:
            m.exit_code_by_key[k] = None
        if keys:
            m.save()
        count += len(keys)
    return count


# --- reporting --------------------------------------------------------------------------------
def load_equivalents(path: Path | None) -> dict[str, dict]:
    if path is None or not path.exists():
        return {}
    entries = json.loads(path.read_text())
    return {e["mutant"]: e for e in entries}


def added_lines(diff: str) -> str:
    return "\n".join(line[1:].strip() for line in diff.splitlines()
                     if line.startswith("+") and not line.startswith("+++"))


def collect(modules: list[Path], equivalents: dict[str, dict], with_diffs: bool = True) -> dict:
    from mutmut.mutation.data import SourceFileMutationData
    from mutmut.mutation.diff_apply import get_diff_for_mutant
    from mutmut.stats import status_by_exit_code
    from mutmut.utils.format_utils import orig_function_and_class_names_from_key

    report: dict = {"modules": {}, "survivors": [], "stale_equivalents": []}
    seen_equivalent: set[str] = set()
    for path in modules:
        data = SourceFileMutationData(path=path)
        data.load()
        counts = {k: 0 for k in (KILLED, SURVIVED, TIMEOUT, NO_TESTS, SUSPICIOUS, SKIPPED, NOT_CHECKED)}
        counts["other"] = 0
        equivalent = accepted = 0
        for key, code in sorted(data.exit_code_by_key.items(), key=lambda kv: _mutant_sort_key(kv[0])):
            status = status_by_exit_code[code]
            if status in ("caught by type check", "segfault"):
                status = KILLED if status == "segfault" else SKIPPED
            counts[status if status in counts else "other"] += 1
            if status not in NOT_KILLED:
                continue
            func, cls = orig_function_and_class_names_from_key(key)
            diff = get_diff_for_mutant(key, path=path) if with_diffs or key in equivalents else ""
            entry = {"module": path.stem, "function": f"{cls}.{func}" if cls else func, "mutant": key,
                     "status": status, "diff": diff if with_diffs else ""}
            eq = equivalents.get(key)
            if eq is not None:
                if eq.get("mutated") is not None and eq["mutated"] != added_lines(diff):
                    report["stale_equivalents"].append(
                        {"mutant": key, "expected": eq["mutated"], "now": added_lines(diff)})
                else:
                    seen_equivalent.add(key)
                    if eq.get("kind", "equivalent") == "equivalent":
                        entry["equivalent"] = eq["reason"]
                        equivalent += 1
                    else:  # judged, but not equivalent: it stays in the kill rate's denominator
                        entry["accepted"] = f"{eq['kind']}: {eq['reason']}"
                        accepted += 1
            report["survivors"].append(entry)
        total = sum(counts.values())
        tested = total - counts[SKIPPED] - counts[NOT_CHECKED]
        detected = counts[KILLED] + counts[TIMEOUT]
        report["modules"][path.stem] = {
            "path": str(path), "mutants": total, "killed": counts[KILLED], "survived": counts[SURVIVED],
            "timeouts": counts[TIMEOUT], "no_tests": counts[NO_TESTS], "suspicious": counts[SUSPICIOUS],
            "skipped": counts[SKIPPED], "not_checked": counts[NOT_CHECKED], "other": counts["other"],
            "kill_rate": detected / tested if tested else None,
            "equivalent": equivalent, "accepted": accepted,
            "kill_rate_non_equivalent": detected / (tested - equivalent) if tested - equivalent else None,
        }
    mods = report["modules"].values()
    tot = {k: sum(m[k] for m in mods) for k in ("mutants", "killed", "survived", "timeouts", "no_tests",
                                                 "suspicious", "skipped", "not_checked", "other", "equivalent",
                                                 "accepted")}
    tested = tot["mutants"] - tot["skipped"] - tot["not_checked"]
    detected = tot["killed"] + tot["timeouts"]
    tot["kill_rate"] = detected / tested if tested else None
    tot["kill_rate_non_equivalent"] = detected / (tested - tot["equivalent"]) if tested - tot["equivalent"] else None
    report["total"] = tot
    # equivalents listed for these modules but not among the survivors any more (killed now, or renamed)
    mod_prefixes = tuple(".".join(p.with_suffix("").parts) + "." for p in modules)
    report["unused_equivalents"] = sorted(k for k in equivalents
                                          if k.startswith(mod_prefixes) and k not in seen_equivalent
                                          and k not in {s["mutant"] for s in report["stale_equivalents"]})
    return report


def _mutant_sort_key(key: str):
    stem, _, num = key.rpartition("__mutmut_")
    return (stem, int(num) if num.isdigit() else 0)


def _pct(x) -> str:
    return "   -  " if x is None else f"{100 * x:5.1f}%"


def print_report(report: dict, show_diffs: bool, show_equivalent: bool) -> None:
    cols = ("mutants", "killed", "survived", "timeouts", "no_tests", "suspicious", "equivalent")
    head = f"{'module':<14}" + "".join(f"{c:>11}" for c in cols) + f"{'kill rate':>11}{'non-equiv':>11}"
    print(head)
    print("-" * len(head))
    for name, m in [*report["modules"].items(), ("TOTAL", report["total"])]:
        if name == "TOTAL":
            print("-" * len(head))
        print(f"{name:<14}" + "".join(f"{m[c]:>11}" for c in cols)
              + f"{_pct(m['kill_rate']):>11}{_pct(m['kill_rate_non_equivalent']):>11}")
    if report["total"]["accepted"]:
        print(f"({report['total']['accepted']} survivors judged not worth a test, e.g. default values: "
              "they count as survivors in both rates)")
    if report["total"]["not_checked"] or report["total"]["other"]:
        print(f"(not checked: {report['total']['not_checked']}, other verdicts: {report['total']['other']})")
    survivors = [s for s in report["survivors"] if show_equivalent or not ("equivalent" in s or "accepted" in s)]
    if survivors:
        print(f"\nsurvivors ({len(survivors)}" + ("" if show_equivalent else ", judged ones hidden") + "):")
    for s in survivors:
        tag = (f"  [equivalent: {s['equivalent']}]" if "equivalent" in s
               else f"  [{s['accepted']}]" if "accepted" in s else "")
        print(f"\n== {s['module']}.{s['function']}  {s['mutant'].rpartition('.')[2]}  ({s['status']}){tag}")
        if show_diffs and s["diff"]:
            print("\n".join(line for line in s["diff"].splitlines()[2:]))
    for s in report["stale_equivalents"]:
        print(f"\nwarning: {s['mutant']} is listed as equivalent for\n    {s['expected']}\n"
              f"but mutates\n    {s['now']}\n  (the function changed: judge it again)")
    if report["unused_equivalents"]:
        print(f"\nlisted as equivalent but not surviving now: {', '.join(report['unused_equivalents'])}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="modules: " + ", ".join(core_modules()))
    ap.add_argument("--modules", default=",".join(DEFAULT_MODULES),
                    help="comma-separated modules of daif_mav/core, or 'all' (default: %(default)s)")
    ap.add_argument("--tests", nargs="+", default=list(DEFAULT_TESTS), metavar="FILE",
                    help="test files or globs, relative to the repo (default: %(default)s)")
    ap.add_argument("--deselect", action="append", default=None, metavar="NODEID",
                    help="a test node id (prefix) to leave out, repeatable (default: "
                         + " ".join(DEFAULT_DESELECT) + "); --deselect '' for none")
    ap.add_argument("--max-children", type=int, default=2, help="parallel mutant workers (default: 2)")
    ap.add_argument("--nice", type=int, default=10, help="niceness added to this process (default: 10)")
    ap.add_argument("--json", metavar="FILE", help="write the counts and survivors as JSON")
    ap.add_argument("--reuse", action="store_true",
                    help="keep mutants/ and re-test only the mutants not killed last time")
    ap.add_argument("--only", action="append", metavar="GLOB",
                    help="test only the mutants whose name matches (repeatable), e.g. "
                         "'daif_mav.core.paths.xǁWaypointPathǁcross_track__mutmut_*' or '*x_line_path*'; "
                         "with --reuse the others keep their last verdict")
    ap.add_argument("--report-only", action="store_true", help="report the results in mutants/ without running")
    ap.add_argument("--equivalent", default=str(EQUIVALENT_FILE), metavar="FILE",
                    help="JSON list of {mutant, mutated, reason[, kind]} judged by a human: kind 'equivalent' "
                         "(the default) leaves the non-equivalent kill rate, any other kind (e.g. 'constant') "
                         "is only labelled (default: %(default)s)")
    ap.add_argument("--no-diffs", action="store_true", help="list survivors without their diffs")
    ap.add_argument("--hide-equivalent", action="store_true", help="leave the survivors judged in --equivalent out of the list")
    args = ap.parse_args(argv)
    args.deselect = [d for d in (list(DEFAULT_DESELECT) if args.deselect is None else args.deselect) if d]

    if args.max_children < 1:
        ap.error("--max-children must be >= 1")
    try:
        import mutmut
    except ImportError:
        ap.error("mutmut is not installed: pip install mutmut==3.8.1")
    if not getattr(mutmut, "__version__", "").startswith(MUTMUT_VERSION):
        print(f"warning: written for mutmut {MUTMUT_VERSION}.x, found {getattr(mutmut, '__version__', '?')}",
              file=sys.stderr)

    os.chdir(ROOT)
    modules = resolve_modules(args.modules)
    tests = resolve_tests(args.tests)
    install_config(mutmut_overrides(modules, tests, args.deselect),
                   selection_id=json.dumps([args.tests, args.deselect]))
    equivalents = load_equivalents(Path(args.equivalent) if args.equivalent else None)

    code = 0
    if not args.report_only:
        if args.nice:
            os.nice(args.nice)
        names = list(args.only or [])
        run_file = Path("mutants") / "daif-mutation-run.json"
        this_run = {"modules": [str(m) for m in modules], "tests": args.tests, "deselect": args.deselect}
        if args.reuse and run_file.exists():
            last = json.loads(run_file.read_text())
            if last["modules"] != this_run["modules"]:
                # mutmut would copy the unmutated source over the other modules' mutants
                ap.error(f"--reuse needs the cached run's modules ({','.join(Path(m).stem for m in last['modules'])}); "
                         "run without --reuse to start afresh")
        if args.reuse and Path("mutants").exists():
            if not names:
                print(f"re-testing the {forget_not_killed(modules)} mutants not killed last time "
                      "(and any whose function changed)")
        elif Path("mutants").exists():
            shutil.rmtree("mutants")
        link_mapped_packages()
        run_file.parent.mkdir(exist_ok=True)
        run_file.write_text(json.dumps(this_run) + "\n")
        print(f"mutating {', '.join(str(m) for m in modules)}\n"
              f"tests: {' '.join(tests)}" + "".join(f" --deselect {d}" for d in args.deselect), flush=True)
        code = run_mutmut(args.max_children, names)
    elif not Path("mutants").exists():
        ap.error("--report-only: no mutants/ folder, run without it first")

    report = collect(modules, equivalents, with_diffs=not args.no_diffs)
    report["modules_run"] = [str(m) for m in modules]
    report["tests"] = tests
    report["deselected"] = args.deselect
    print()
    print_report(report, show_diffs=not args.no_diffs, show_equivalent=not args.hide_equivalent)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2, ensure_ascii=False) + "\n")
        print(f"\nwrote {out}")
    return code


if __name__ == "__main__":
    sys.exit(main())
