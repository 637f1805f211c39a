"""One module per ``hil`` verb: argument parsing and printing only; the work is done by the
runners, replay, faults, sweep and bench packages."""
