"""kneetrack core: pure computation and file formats (no Qt, no VTK), in layers.

Each layer imports only the layers below it (checked by the import-linter
contract in ``pyproject.toml``, run by the test suite)::

    runs          the one run path (CLI, GUI, benchmarks): RunConfig, run_trial
    analysis      accuracy against a truth, review of suspect instants
    registration  similarity, optimisers, single-body tracking, MbMBT
    knee          anatomical frames, Grood-Suntay, knee model, ratio model
    render        DRRs
    io            readers and writers of files (trial, calibrations, volumes, .tra, CSV)
    geometry      transforms, cameras, volume grids
    errors, threads

``phantom`` (test data) sits outside the stack: only tests, benchmarks and the
demo/phantom commands import it.
"""
