"""One thin module per `vogs-cp` command (``add_arguments`` and ``main``); no command imports another."""
