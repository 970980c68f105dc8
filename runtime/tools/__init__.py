"""Developer tools: the `bpg` CLI, `bpg run`, metrics, rendering; apps need not ship them."""
