"""MCAP logs: schemas, the writer both processes use, the reader, and the analysis."""
