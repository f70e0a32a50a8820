"""One module per ``tpods`` subcommand (see ``tpods_vision.cli``)."""
