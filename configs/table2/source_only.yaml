# A reference row of Table II (not in the paper's) and of Fig. 3: the offline model evaluated after every step
# (no online learning, so the memory size does not matter). Swept with Table II so that plots.py fig3 finds
# it beside the others.
method: {name: source_only}
