"""What is done with runs: metrics and summaries, run data from message
streams, plots, the paper's reproduction, the evaluations (ablation,
random drives, sweeps), the one-step bound, the falsifier and the
clairvoyant bound, and the back-ends that spread runs over cores."""
