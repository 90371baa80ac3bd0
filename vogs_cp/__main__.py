from vogs_cp.cli import entry

entry()
