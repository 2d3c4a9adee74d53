"""`pih view`: the interactive PiH debugger (viser). Entry point: :func:`viewer.app.serve`."""
