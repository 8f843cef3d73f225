import json, glob, sys, os
# usage: att-table.py NAME:SEED:DIAG:RUN[:UPTO] ... (UPTO: the class loss is the last 100 steps before attention step UPTO, default 1500)
rows = []
def load(path):
    fs = glob.glob(path + '/*/diagnose.json')
    return json.load(open(fs[0])) if fs else None
def last_cls(run, upto):
    # mean of the last 10 logged rows' att_class (the last 100 steps before attention step `upto`)
    lines = [l.strip().split(',') for l in open(f'/work/runs/{run}/metrics-att.csv')]
    head = [l for l in lines if l[0] == 'att_step'][-1]; i = head.index('att_class')
    vals = [float(l[i]) for l in lines[1:] if len(l) > i and l[0] != 'att_step' and int(l[0]) < upto]
    return sum(vals[-10:]) / len(vals[-10:])
print('| run | seed | O_RC both (running) | O_RC both (batch stats) | covered tasks (clean, ≥30 % inside) | shut tasks (clean, whole-frame mean < 0.01) | eval clutter: mask on target / whole frame | open share (O_RC) | last 100 steps\' class loss |')
print('|---|---|---|---|---|---|---|---|---|')
for run, seed, diag, rdir, *upto in (x.split(":") for x in sys.argv[1:]):
    upto = int(upto[0]) if upto else 1500
    d = load(f'/work/runs/{diag}'); b = load(f'/work/runs/{diag}-bs')
    if d is None: continue
    rc = d['attention_rc']; ev = d['attention_eval']
    cov = sum(1 for t in d['attention_by_task'] if t['clean']['target_inside'] >= 0.30)
    sel = ev['target_weight'] / ev['mean_weight']
    shut = sum(1 for t in d['attention_by_task'] if t['clean']['mean_weight'] < 0.01)
    print(f"| {run} | {seed} | {rc['both_accuracy']*100:.1f} % | {b['attention_rc']['both_accuracy']*100:.1f} % | {cov} | {shut} | {ev['target_weight']:.3f} / {ev['mean_weight']:.3f} = {sel:.1f}× | {rc['open_share']*100:.1f} % | {last_cls(rdir, upto):.2f} |")
