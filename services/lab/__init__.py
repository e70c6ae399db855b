"""The lab layer: what composes several services, above the services themselves, in three
kinds: `experiments` (the one-process experiment and rollout, the test bank, sweeps and
their report), `launcher` (`lfi up`: a run's services as processes, their secrets, their
supervision and progress) and `proofs` (benchmarks, the fuzzer, the two-host run). The
proofs use the launcher, and the launcher scores runs on the experiments' test bank;
never the other way (pyproject.toml's import contracts)."""
