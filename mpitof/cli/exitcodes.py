"""Exit codes of the ``mpitof`` command (documented in the README)."""

OK = 0
#: Unexpected internal error (a bug: please report the traceback printed with --debug).
FAILURE = 1
#: Bad command line, bad config or bad setting.
USAGE = 2
#: The device could not be reached or failed during the run.
DEVICE = 3
#: A file could not be written or read.
STORAGE = 4
#: The solver could not decompose the data.
SOLVER = 5
#: The capture daemon answered and refused the request (its error code is in the message).
DAEMON_REFUSED = 6
#: The command needs an optional dependency that is not installed; the line names the
#: extra that brings it (``pip install 'mpitof[plot]'``), see :mod:`mpitof.extras`.
MISSING_EXTRA = 7
#: Some files of a batch (``mpitof solve`` of several files) could not be decomposed;
#: the summary names each with its reason, and the others are done.
BATCH_INCOMPLETE = 8
#: The capture was interrupted by SIGINT/SIGTERM; the file is marked ``aborted``.
INTERRUPTED = 130
