"""A study's finished runs as a folder of files: export and import."""
