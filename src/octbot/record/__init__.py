"""Session recording: every session to one MCAP file (schema.py, writer.py, recorder.py), read back
(reader.py, truncated files too) and exported (export.py). The re-run through the controller lives
in experiments/rerun.py: this package sits beside control/ and may not import it."""
