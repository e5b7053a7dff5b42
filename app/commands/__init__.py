"""One module per ``kneetrack`` subcommand (see ``app.cli``)."""
