"""The model every engine shares: scenes, packings, load paths, measures, run directories."""
