"""The one run path: validated configuration and the trial runs shared by CLI, GUI and benchmarks."""
