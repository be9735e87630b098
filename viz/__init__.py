"""viz: rerun logging and blueprint, the live pipeline thread, progress/status, and the CLI."""
import os as _os

# Set before rerun is first imported (its logger reads this once): live .rrd files are written
# without a footer on purpose and get it at the end (viz/recording.py), so rerun's warning about
# that would only mislead. A RUST_LOG set by the user wins.
_os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")
