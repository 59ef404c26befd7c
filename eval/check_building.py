#!/usr/bin/env python3
"""Checks one building of an eval report by hand: the same queries localized by the main command
(`localize-scan --map ... --scans ... --format jsonl`), scored with EVAL.md's rules against gt.csv,
must give the answers and figures that eval/results.jsonl and eval/summary.json hold.

usage: check_building.py EVAL_DIR BUILDING METHOD MAIN_COMMAND_JSONL GT_CSV
"""
import csv, json, math, sys

eval_dir, building, method, main_jsonl, gt_csv = sys.argv[1:6]
report = [json.loads(l) for l in open(f"{eval_dir}/results.jsonl")]
report = {r["index"]: r for r in report if r["building"] == building and r["requested_method"] == method}
main = {r["index"]: r for r in map(json.loads, open(main_jsonl))}
gt = {int(r["index"]): r for r in csv.DictReader(open(gt_csv))}
summary = next(s for s in json.load(open(f"{eval_dir}/summary.json"))
               if s["building"] == building and s["method"] == method)["summary"]

def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi

outcomes, errors, same = {"correct": 0, "wrong": 0, "abstained": 0}, [], 0
for k in sorted(report):
    a, g = main[k], gt[k]
    assert g["localizable"] == "1", f"query {k} is not localizable"
    if a["status"] == "localized":
        dt = math.hypot(a["x"] - float(g["x"]), a["y"] - float(g["y"]))
        dr = abs(math.degrees(wrap(a["theta"] - float(g["theta"]))))
        o = "correct" if dt <= 0.30 and dr <= 3.0 else "wrong"
        if o == "correct":
            errors.append(dt)
    else:
        o = "abstained"
    outcomes[o] += 1
    r = report[k]
    same += (r["status"], r["x"], r["y"], r["theta"]) == (a["status"], a["x"], a["y"], a["theta"])
    assert r["outcome"] == o, f"query {k}: report says {r['outcome']}, the rules say {o}"

n = len(report)
errors.sort()
median = errors[math.ceil(0.5 * len(errors)) - 1] if errors else None
print(f"{building} {method}: {n} queries, identical answers {same}/{n}")
print(f"  by hand: correct {100*outcomes['correct']/n:.1f} %, wrong {100*outcomes['wrong']/n:.1f} %, "
      f"abstained {100*outcomes['abstained']/n:.1f} %, median error of correct {median}")
print(f"  summary: correct {summary['correct_pct']:.1f} %, wrong {summary['wrong_pct']:.1f} %, "
      f"abstained {summary['abstained_pct']:.1f} %, median error of correct {summary['median_translation_m']}")
assert summary["n"] == n
assert abs(summary["correct_pct"] - 100 * outcomes["correct"] / n) < 1e-9
assert abs(summary["wrong_pct"] - 100 * outcomes["wrong"] / n) < 1e-9
assert median == summary["median_translation_m"] or abs(median - summary["median_translation_m"]) < 1e-12
print("  agree")
