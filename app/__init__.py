"""kneetrack application layer: Qt GUI, VTK views, workers and the CLI."""
