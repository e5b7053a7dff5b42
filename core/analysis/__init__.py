"""Analysis of results: accuracy against a truth, review of suspect instants."""
