"""Proving the system: `lfi bench` (what the bus costs, the async latency, the simulated
truck's speed), `lfi fuzz` (mutated payloads to every decoder) and `lfi two-hosts` (a
secured run over a delayed, lossy link between two network namespaces)."""
