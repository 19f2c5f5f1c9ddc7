"""Tuning constants that several solver modules share."""

SPARSE_ABOVE = 1000  # tasks in one class solve above which candidate edges are pruned
SEARCH_BUDGET = 400  # class solves the heterogeneous label search may spend
CANDIDATES = 24  # cheapest feasible predecessors kept per task in a sparse solve
