"""Welch's t interval (scipy) of the difference of two sets of runs' end steps, for the
comparisons `cos-grf report` cannot make from run folders: a cell known only by a report's
summary (stats:MEAN,STD,N) or an evaluation before each run's last (STEP). Every pair of
variants of a scenario, and every `--vs` value within a variant, the report compares itself
(its comparison.csv, the same computation).

Usage: .venv/bin/python scripts/analysis/welch.py LABEL_A SIDE_A LABEL_B SIDE_B [STEP]
SIDE: a glob of runs' eval.csv files ('DIR/cos/seed*/eval.csv'), or stats:MEAN,STD,N for a cell
known only by a report's summary (end_steps.csv: the mean and the population std of N seeds).
STEP: the evaluation row to take (default: each run's last row)."""
import csv, glob, math, sys
from scipy import stats


def finals(pattern, step):
    out = []
    for f in sorted(glob.glob(pattern)):
        rows = list(csv.DictReader(open(f)))
        row = rows[-1] if step is None else next((r for r in rows if int(r['step']) == step), None)
        if row is None:
            sys.exit(f"welch.py: {f} has no evaluation at step {step}; its steps: {[int(r['step']) for r in rows]}")
        out.append(float(row['end_step_mean']))
    return out


def summary(side, step):
    """(mean, sample std, n, what to print) of one side."""
    if side.startswith('stats:'):
        mean, pop_std, n = side[len('stats:'):].split(',')
        mean, pop_std, n = float(mean), float(pop_std), int(n)
        return mean, pop_std * math.sqrt(n / (n - 1)), n, f"(mean {mean:.2f}, std {pop_std:.4f}, n={n})"
    values = finals(side, step)
    if len(values) < 2:
        sys.exit(f"welch.py: {side!r} matches {len(values)} eval.csv file(s); a side needs two runs or more")
    return sum(values) / len(values), stats.tstd(values), len(values), str(values)


if len(sys.argv) not in (5, 6) or sys.argv[1] in ('-h', '--help'):
    sys.exit(__doc__)
la, sa, lb, sb = sys.argv[1:5]
step = int(sys.argv[5]) if len(sys.argv) > 5 else None
(ma, sda, na, pa), (mb, sdb, nb, pb) = summary(sa, step), summary(sb, step)
va, vb = sda**2 / na, sdb**2 / nb
df = (va + vb) ** 2 / (va**2 / (na - 1) + vb**2 / (nb - 1))
half = stats.t.ppf(0.975, df) * math.sqrt(va + vb)
p = stats.ttest_ind_from_stats(ma, sda, na, mb, sdb, nb, equal_var=False).pvalue
print(f"{la} {pa} - {lb} {pb}{'' if step is None else f' at step {step}'}: "
      f"{ma - mb:+.2f} [{ma - mb - half:+.2f}, {ma - mb + half:+.2f}], df={df:.2f}, p={p:.3f}")
