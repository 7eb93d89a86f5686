"""One module per concern of the HTTP API; app.py includes each router."""
