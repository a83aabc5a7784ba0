-- The tile cache index (one treeon instance): one row per cached tile response. The bytes
-- live in files named after `id`; a row is written only after its file is complete.
CREATE TABLE tiles (
    id            TEXT PRIMARY KEY NOT NULL, -- sha256 (hex) of the full cache key
    dataset       TEXT    NOT NULL,
    data_version  TEXT    NOT NULL,          -- the rasters' fingerprint
    model_version TEXT    NOT NULL,          -- name/version of the reconstructor ('' when none ran)
    z             INTEGER NOT NULL,
    x             INTEGER NOT NULL,
    y             INTEGER NOT NULL,
    format        TEXT    NOT NULL,          -- las, laz, glb, json
    variant       TEXT    NOT NULL,          -- canonical query options ('' for the defaults)
    size          INTEGER NOT NULL,          -- bytes of the stored file
    sha256        TEXT    NOT NULL,          -- of the stored bytes (the ETag)
    trees         INTEGER NOT NULL,
    created_at    INTEGER NOT NULL           -- unix seconds
);
CREATE INDEX tiles_by_dataset ON tiles (dataset, z, x, y);
CREATE INDEX tiles_by_tile ON tiles (z, x, y);
