"""viz: rerun logging and blueprint, the live pipeline thread, progress/status, and the CLI."""
import os as _os

# Set before rerun is first imported (its logger reads this once). rerun's own log lines are
# multi-line noise where gyromag reports in one line what went wrong (viz/recording.py: a viewer
# that cannot be reached or went away, an .rrd that cannot be written), or are misleading (live
# .rrd files are written without a footer on purpose and get it at the end). A RUST_LOG set by
# the user wins (RUST_LOG=warn shows them).
_os.environ.setdefault("RUST_LOG", "off")
