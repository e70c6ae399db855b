"""Running experiments: the paper's protocol in one process (`lfi experiment`), rollouts of
scripted drivers, the fixed test bank's scores (`lfi evaluate`), sweeps over a grid of
settings (`lfi sweep`) and their report (`lfi report`), and the offline studies beside
them (the learning ladder, action fit, bf16 equivalence, lane traces)."""
