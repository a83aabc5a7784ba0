-- The tile cache index shared by several treeon instances: one row per cached tile
-- response. The bytes live in the object store under a name made from `id`; a row is
-- written only after its object is stored.
CREATE TABLE tiles (
    id            TEXT PRIMARY KEY NOT NULL, -- sha256 (hex) of the full cache key
    dataset       TEXT    NOT NULL,
    data_version  TEXT    NOT NULL,          -- the rasters' fingerprint
    model_version TEXT    NOT NULL,          -- name/version of the reconstructor ('' when none ran)
    z             BIGINT  NOT NULL,
    x             BIGINT  NOT NULL,
    y             BIGINT  NOT NULL,
    format        TEXT    NOT NULL,          -- las, laz, glb, json
    variant       TEXT    NOT NULL,          -- canonical query options ('' for the defaults)
    size          BIGINT  NOT NULL,          -- bytes of the stored file
    sha256        TEXT    NOT NULL,          -- of the stored bytes (the ETag)
    trees         BIGINT  NOT NULL,
    created_at    BIGINT  NOT NULL           -- unix seconds
);
CREATE INDEX tiles_by_dataset ON tiles (dataset, z, x, y);
CREATE INDEX tiles_by_tile ON tiles (z, x, y);
