"""The pack contract behind one package, one job a module; the only place that imports h5py.

    layout      schema versions, dataset names, per-tile columns; dataset walks and sha256
    codec       pure encodings: canonical manifest JSON, per-tile CRC32, int8 / int4 features
    opening     open a finished pack and refuse what cannot be trusted
    tilecheck   each tile against its CRC on its first read
    reader      `Pack`: columns, tiles, dense features, heights, the index
    partial     the partial file a build writes: create, or resume at its committed rows
    writer      `PackWriter`: append batches, commit, finalize
    verify      `mapdb verify`
    summary     `mapdb info`

Callers import from `mapdb.pack`, which re-exports the contract's public names.
"""
