"""Per update of each CoS run: codebook usage and perplexity, and entropy, from its train.csv.
Usage: python3 scripts/analysis/codebook_trace.py NAME=RUN_DIR ... > codebook_per_update.csv"""
import csv, sys
out = csv.writer(sys.stdout)
out.writerow(["run", "step", "codebook_usage", "codebook_perplexity", "entropy"])
for arg in sys.argv[1:]:
    name, run = arg.split("=", 1)
    for r in csv.DictReader(open(f"{run}/train.csv")):
        out.writerow([name, r["step"], r["codebook_usage"], r["codebook_perplexity"], r["entropy"]])
