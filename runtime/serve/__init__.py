"""`bpg serve`: wire format, socket server, workers, client; apps that embed need not ship it."""
