"""The pack contract: write, resume, finalize, open, verify, summarize (the code: `mapdb.store`).

A pack is one HDF5 file with columnar datasets, one row per tile, described in
`schemas/pack-layout.md`; its root attribute `manifest` (JSON, `schemas/manifest.schema.json`)
says how it was built and holds a sha256 per dataset. `PackWriter` writes `PACK.partial` a whole
batch at a time and records the committed row count only after the rows are flushed, so an
interrupted build resumes at a batch boundary. `Pack` opens a finished pack read-only and refuses
anything it cannot trust (not HDF5, truncated, unfinished, other schema version, missing datasets,
a manifest that does not validate against its schema). Every tile's rows carry a CRC32
(`/tiles/crc`, `tile_crc`) that `Pack` checks the first time the tile is read: a damaged tile is
recorded in `Pack.damaged` and refused (`DamagedTileError`), so a query skips it and says so.
"""

# Re-exported: callers (build, packops, query, cli, tools, tests) import the contract from here.
from mapdb.store.codec import (dense_encoding, dequantize_dense, dumps_manifest,  # noqa: F401
                               quantize_dense, tile_crc)
from mapdb.store.layout import (BATCH_KEYS, BLOB_CHUNK, COLUMNS, CRC, DATASETS,  # noqa: F401
                                DENSE_DTYPES, DENSE_LEVELS, DENSE_SCALE, FORMAT, GZIP_LEVEL,
                                GZIP_LEVEL_DENSE, HASH_BLOCK_BYTES, HEIGHT, HEIGHT_COLUMN,
                                IMAGE_FORMATS, INDEX, JPEG_BYTES, JPEG_LENGTH, JPEG_OFFSET, LIBVER,
                                MANIFEST_SCHEMA, READABLE_VERSIONS, REQUIRED_MANIFEST_KEYS,
                                ROW_CHUNK_BYTES, ROW_DATASETS, SCHEMA_VERSION, dataset_sha256,
                                schema_for)
from mapdb.store.layout import walk_datasets as _walk_datasets  # noqa: F401 (mapdb.packops)
from mapdb.store.reader import Pack  # noqa: F401
from mapdb.store.summary import (QUERY_BASE_BYTES, QUERY_DENSE_CACHE,  # noqa: F401
                                 QUERY_TILE_CACHE, QUERY_TILE_ENTRY_PER_PX,
                                 QUERY_WORST_BASE_BYTES, STORAGE_GROUPS, format_info, info,
                                 query_memory, storage)
from mapdb.store.verify import IVFPQ_SELF_RECALL, VERIFY_SAMPLE, verify  # noqa: F401
from mapdb.store.writer import PackWriter  # noqa: F401
