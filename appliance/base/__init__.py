"""The bottom layer: the exception root, the backend registry, the typed settings helper and small
process helpers. Every other package imports it; it imports nothing of ours."""
