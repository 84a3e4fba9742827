"""CM2 training data: collection along reference paths, the LMDB sample store and training batches."""
