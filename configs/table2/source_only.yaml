# Fig. 3 reference, not a Table II row: the offline model evaluated after every step (no online learning,
# so the memory size does not matter). Swept with Table II so that plots.py fig3 finds it beside the others.
method: {name: source_only}
