"""Importers from robot log and dataset formats into tempsample stores."""
