"""Start-up: preparing (prepare.py), the server's composition root (server.py), an adapt process's (worker.py)."""
