"""The operator console: a viser web UI beside the daemon (live imaging, the 3D scene, state and
controls, plots and device health).

Data flows one way: the console takes snapshots of SharedState on the daemon's loop (cheap: it
copies references), renders them in a worker thread, and sends operator commands back through the
daemon's one validated command path, `Daemon.command`."""
