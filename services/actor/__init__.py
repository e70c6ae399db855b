"""The actor: one vehicle, its backend, its policy and its backtracking adder."""
