"""uwbledger.app -- the command line (``uwbledger <command>``): one module per command, on the top floor.

Every other room is a library; only this package parses arguments, prints to
the terminal and turns the project's errors (:class:`uwbledger.errors.UwbledgerError`)
into one line and an exit code.
"""
