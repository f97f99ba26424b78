//! Map tiles for `emloc web` without a network: an MBTiles file
//! (`--tiles mbtiles:FILE`) or a folder of `Z/X/Y.png` tiles (`--tiles
//! dir:PATH`), served by the page server itself at `tiles/{z}/{x}/{y}`
//! (docs/WEB.md).
//!
//! MBTiles (the 1.3 specification) is SQLite with a table or view
//! `tiles(zoom_level, tile_column, tile_row, tile_data)` whose rows count
//! from the south (TMS): the page's XYZ tile (z, x, y), y from the north,
//! is row 2^z - 1 - y. The optional `metadata(name, value)` table gives
//! the format (vector tiles, `pbf`, are refused: the page draws images)
//! and the attribution. The file is opened read-only. A folder holds
//! `Z/X/Y.EXT` with one image extension for all (png, jpg, jpeg or webp,
//! found at start). Either way the zoom levels held are passed to the page,
//! which draws the nearest level it has when the view wants another.
//!
//! The content type is the image's own (by its first bytes), so a file
//! that claims PNG and holds JPEG still shows.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use rusqlite::{Connection, OpenFlags, OptionalExtension};

/// Deepest zoom level taken (Web Mercator tiles stop being useful past it).
pub const MAX_ZOOM: u8 = 30;
/// The tile URL template the page uses for local tiles (relative to the page).
pub const LOCAL_TEMPLATE: &str = "tiles/{z}/{x}/{y}";

/// Why a tile source cannot be used (exit status 2).
#[derive(Debug, thiserror::Error)]
pub enum TileError {
    #[error("--tiles mbtiles:{path}: {why}")]
    MbTiles { path: String, why: String },
    #[error("--tiles dir:{path}: {why}")]
    Dir { path: String, why: String },
}

/// Where the page's tiles come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TileSource {
    /// A URL template with `{z}`, `{x}`, `{y}`: the browser fetches them.
    Template(String),
    /// An MBTiles file, served here.
    MbTiles(PathBuf),
    /// A folder of `Z/X/Y.EXT` tiles, served here.
    Dir(PathBuf),
}

impl TileSource {
    /// The value of `--tiles`: `mbtiles:FILE`, `dir:PATH`, or a template.
    pub fn parse(value: &str) -> Self {
        if let Some(p) = value.strip_prefix("mbtiles:") {
            TileSource::MbTiles(PathBuf::from(p))
        } else if let Some(p) = value.strip_prefix("dir:") {
            TileSource::Dir(PathBuf::from(p))
        } else {
            TileSource::Template(value.to_string())
        }
    }
}

/// A tile, with its content type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tile {
    pub data: Vec<u8>,
    pub content_type: &'static str,
}

/// The content type of an image by its first bytes.
pub fn image_type(data: &[u8]) -> &'static str {
    if data.starts_with(b"\x89PNG\r\n\x1a\n") {
        "image/png"
    } else if data.starts_with(&[0xff, 0xd8, 0xff]) {
        "image/jpeg"
    } else if data.len() >= 12 && &data[..4] == b"RIFF" && &data[8..12] == b"WEBP" {
        "image/webp"
    } else if data.starts_with(b"GIF8") {
        "image/gif"
    } else {
        "application/octet-stream"
    }
}

enum Store {
    MbTiles(Mutex<Connection>),
    Dir { root: PathBuf, ext: String },
}

/// Tiles served by `emloc web`, with counts of what was asked.
pub struct LocalTiles {
    store: Store,
    /// What `--tiles` said, for messages.
    pub name: String,
    pub min_zoom: u8,
    pub max_zoom: u8,
    /// The MBTiles `attribution`, HTML tags taken out.
    pub attribution: Option<String>,
    served: AtomicU64,
    missing: AtomicU64,
}

impl std::fmt::Debug for LocalTiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalTiles")
            .field("name", &self.name)
            .field("zoom", &(self.min_zoom..=self.max_zoom))
            .finish_non_exhaustive()
    }
}

fn without_tags(html: &str) -> String {
    let mut out = String::new();
    let mut in_tag = false;
    for c in html.chars() {
        match c {
            '<' => in_tag = true,
            '>' => in_tag = false,
            c if !in_tag => out.push(c),
            _ => {}
        }
    }
    out.trim().to_string()
}

fn zoom_of(v: i64) -> Option<u8> {
    u8::try_from(v).ok().filter(|z| *z <= MAX_ZOOM)
}

impl LocalTiles {
    /// Open an MBTiles file or a tile folder (not a template: `None`).
    ///
    /// # Errors
    /// [`TileError`]: a file that is missing, not SQLite, not MBTiles,
    /// holds vector tiles or no tiles; a folder that is missing or holds
    /// no `Z/X/Y.EXT` tile.
    pub fn open(source: &TileSource) -> Result<Option<Self>, TileError> {
        match source {
            TileSource::Template(_) => Ok(None),
            TileSource::MbTiles(p) => Self::open_mbtiles(p).map(Some),
            TileSource::Dir(p) => Self::open_dir(p).map(Some),
        }
    }

    fn open_mbtiles(path: &Path) -> Result<Self, TileError> {
        let err = |why: String| TileError::MbTiles {
            path: path.display().to_string(),
            why,
        };
        match std::fs::metadata(path) {
            Ok(m) if m.is_file() => {}
            Ok(_) => return Err(err("not a file".into())),
            Err(e) => return Err(err(e.to_string())),
        }
        let conn =
            Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX)
                .map_err(|e| err(format!("cannot open it as SQLite: {e}")))?;
        let zooms: (Option<i64>, Option<i64>) = conn
            .query_row("SELECT min(zoom_level), max(zoom_level) FROM tiles", [], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .map_err(|e| err(format!("not an MBTiles file (no readable tiles table: {e})")))?;
        // the columns the requests use, checked once here
        conn.prepare("SELECT tile_data FROM tiles WHERE zoom_level = ?1 AND tile_column = ?2 AND tile_row = ?3")
            .map_err(|e| err(format!("not an MBTiles file: {e}")))?;
        let (Some(lo), Some(hi)) = zooms else {
            return Err(err("holds no tiles".into()));
        };
        let (Some(min_zoom), Some(max_zoom)) = (zoom_of(lo), zoom_of(hi)) else {
            return Err(err(format!("zoom levels {lo} to {hi}: outside 0 to {MAX_ZOOM}")));
        };
        let meta = |name: &str| -> Option<String> {
            conn.query_row("SELECT value FROM metadata WHERE name = ?1", [name], |r| r.get(0))
                .optional()
                .ok()
                .flatten()
        };
        if let Some(format) = meta("format") {
            if format.eq_ignore_ascii_case("pbf") || format.eq_ignore_ascii_case("mvt") {
                return Err(err(format!(
                    "holds vector tiles (format {format}); the page draws image tiles (png, jpg, webp)"
                )));
            }
        }
        let attribution = meta("attribution").map(|a| without_tags(&a)).filter(|a| !a.is_empty());
        Ok(Self {
            name: format!("mbtiles:{}", path.display()),
            store: Store::MbTiles(Mutex::new(conn)),
            min_zoom,
            max_zoom,
            attribution,
            served: AtomicU64::new(0),
            missing: AtomicU64::new(0),
        })
    }

    fn open_dir(root: &Path) -> Result<Self, TileError> {
        let err = |why: String| TileError::Dir {
            path: root.display().to_string(),
            why,
        };
        let numbered = |dir: &Path| -> std::io::Result<Vec<(u32, PathBuf)>> {
            let mut v: Vec<(u32, PathBuf)> = std::fs::read_dir(dir)?
                .filter_map(|e| e.ok())
                .filter(|e| e.path().is_dir())
                .filter_map(|e| Some((e.file_name().to_str()?.parse().ok()?, e.path())))
                .collect();
            v.sort();
            Ok(v)
        };
        if !root.is_dir() {
            return Err(err("no such folder".into()));
        }
        let zooms: Vec<(u8, PathBuf)> = numbered(root)
            .map_err(|e| err(e.to_string()))?
            .into_iter()
            .filter_map(|(z, p)| Some((zoom_of(i64::from(z))?, p)))
            .collect();
        // the extension of the first tile found
        let mut ext = None;
        'find: for (_, zdir) in &zooms {
            for (_, xdir) in numbered(zdir).map_err(|e| err(e.to_string()))? {
                let files = std::fs::read_dir(&xdir).map_err(|e| err(e.to_string()))?;
                for f in files.filter_map(|e| e.ok()) {
                    let p = f.path();
                    let stem_is_number = p
                        .file_stem()
                        .and_then(|s| s.to_str())
                        .is_some_and(|s| s.parse::<u32>().is_ok());
                    let e = p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
                    if let Some(e) =
                        e.filter(|e| stem_is_number && ["png", "jpg", "jpeg", "webp"].contains(&e.as_str()))
                    {
                        ext = Some(e);
                        break 'find;
                    }
                }
            }
        }
        let (Some(ext), Some(first), Some(last)) = (ext, zooms.first(), zooms.last()) else {
            return Err(err("no tile in it (expected Z/X/Y.png, .jpg or .webp files)".into()));
        };
        Ok(Self {
            name: format!("dir:{}", root.display()),
            min_zoom: first.0,
            max_zoom: last.0,
            store: Store::Dir {
                root: root.to_path_buf(),
                ext,
            },
            attribution: None,
            served: AtomicU64::new(0),
            missing: AtomicU64::new(0),
        })
    }

    /// The tile (z, x, y) of the XYZ scheme (y from the north), if held.
    /// Blocking (SQLite, the file system): call it off the async threads.
    ///
    /// # Errors
    /// A read that fails (not a tile that is missing: that is `Ok(None)`).
    pub fn get(&self, z: u8, x: u32, y: u32) -> Result<Option<Tile>, String> {
        let n = 1u64 << z.min(MAX_ZOOM);
        if z > MAX_ZOOM || u64::from(x) >= n || u64::from(y) >= n {
            self.missing.fetch_add(1, Ordering::Relaxed);
            return Ok(None);
        }
        let data = match &self.store {
            Store::MbTiles(conn) => {
                let conn = conn.lock().unwrap_or_else(|p| p.into_inner());
                let row = n - 1 - u64::from(y);
                conn.query_row(
                    "SELECT tile_data FROM tiles WHERE zoom_level = ?1 AND tile_column = ?2 AND tile_row = ?3",
                    rusqlite::params![z, x, row],
                    |r| r.get::<_, Vec<u8>>(0),
                )
                .optional()
                .map_err(|e| format!("{}: tile {z}/{x}/{y}: {e}", self.name))?
            }
            Store::Dir { root, ext } => {
                let p = root.join(z.to_string()).join(x.to_string()).join(format!("{y}.{ext}"));
                match std::fs::read(&p) {
                    Ok(d) => Some(d),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
                    Err(e) => return Err(format!("{}: {e}", p.display())),
                }
            }
        };
        let counter = if data.is_some() { &self.served } else { &self.missing };
        counter.fetch_add(1, Ordering::Relaxed);
        Ok(data.map(|data| Tile {
            content_type: image_type(&data),
            data,
        }))
    }

    /// Tiles served and tiles asked for but not held, so far.
    pub fn counts(&self) -> (u64, u64) {
        (
            self.served.load(Ordering::Relaxed),
            self.missing.load(Ordering::Relaxed),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PNG: &[u8] = b"\x89PNG\r\n\x1a\nrest";

    fn mbtiles(dir: &Path, rows: &[(u8, u32, u32, &[u8])], format: Option<&str>) -> PathBuf {
        let p = dir.join("t.mbtiles");
        let c = Connection::open(&p).unwrap();
        c.execute_batch(
            "CREATE TABLE metadata (name text, value text);
             CREATE TABLE tiles (zoom_level integer, tile_column integer, tile_row integer, tile_data blob);",
        )
        .unwrap();
        for (z, x, row, data) in rows {
            c.execute(
                "INSERT INTO tiles VALUES (?1, ?2, ?3, ?4)",
                rusqlite::params![z, x, row, data],
            )
            .unwrap();
        }
        if let Some(f) = format {
            c.execute("INSERT INTO metadata VALUES ('format', ?1)", [f]).unwrap();
        }
        c.execute(
            "INSERT INTO metadata VALUES ('attribution', '<a href=\"x\">(c) Someone</a>')",
            [],
        )
        .unwrap();
        p
    }

    #[test]
    fn mbtiles_rows_count_from_the_south() {
        let dir = tempfile::tempdir().unwrap();
        // zoom 2: four rows; the XYZ tile y = 0 (north) is TMS row 3
        let p = mbtiles(
            dir.path(),
            &[(2, 1, 3, PNG), (2, 1, 0, b"\xff\xd8\xffjpeg")],
            Some("png"),
        );
        let t = LocalTiles::open(&TileSource::MbTiles(p)).unwrap().unwrap();
        assert_eq!((t.min_zoom, t.max_zoom), (2, 2));
        assert_eq!(t.attribution.as_deref(), Some("(c) Someone"));
        let north = t.get(2, 1, 0).unwrap().unwrap();
        assert_eq!((north.data.as_slice(), north.content_type), (PNG, "image/png"));
        assert_eq!(t.get(2, 1, 3).unwrap().unwrap().content_type, "image/jpeg");
        assert_eq!(t.get(2, 2, 0).unwrap(), None);
        assert_eq!(t.get(2, 4, 0).unwrap(), None, "outside the level");
        assert_eq!(t.counts(), (2, 2));
    }

    #[test]
    fn bad_mbtiles_and_folders_say_what_is_wrong_in_one_line() {
        let dir = tempfile::tempdir().unwrap();
        let junk = dir.path().join("junk.mbtiles");
        std::fs::write(&junk, vec![7u8; 4096]).unwrap();
        let vector = mbtiles(dir.path(), &[(0, 0, 0, b"\x1f\x8b")], Some("pbf"));
        let empty_sqlite = dir.path().join("empty.sqlite");
        Connection::open(&empty_sqlite)
            .unwrap()
            .execute_batch("CREATE TABLE t (a)")
            .unwrap();
        let cases = [
            (TileSource::MbTiles(dir.path().join("none.mbtiles")), "No such file"),
            (TileSource::MbTiles(junk), "not an MBTiles file"),
            (TileSource::MbTiles(empty_sqlite), "not an MBTiles file"),
            (TileSource::MbTiles(vector), "vector tiles"),
            (TileSource::Dir(dir.path().join("nowhere")), "no such folder"),
            (TileSource::Dir(dir.path().to_path_buf()), "no tile in it"),
        ];
        for (source, want) in cases {
            let e = LocalTiles::open(&source).unwrap_err().to_string();
            assert!(e.contains(want) && !e.contains('\n'), "{source:?}: {e}");
        }
    }

    #[test]
    fn a_folder_serves_z_x_y_files() {
        let dir = tempfile::tempdir().unwrap();
        for (z, x, y) in [(3, 4, 2), (5, 1, 1)] {
            let d = dir.path().join(format!("{z}/{x}"));
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(format!("{y}.png")), PNG).unwrap();
        }
        let t = LocalTiles::open(&TileSource::Dir(dir.path().to_path_buf()))
            .unwrap()
            .unwrap();
        assert_eq!((t.min_zoom, t.max_zoom), (3, 5));
        assert_eq!(t.get(3, 4, 2).unwrap().unwrap().data, PNG);
        assert_eq!(t.get(3, 4, 3).unwrap(), None);
        assert_eq!(
            TileSource::parse("https://t/{z}/{x}/{y}.png"),
            TileSource::Template("https://t/{z}/{x}/{y}.png".into())
        );
        assert_eq!(TileSource::parse("dir:a/b"), TileSource::Dir("a/b".into()));
    }
}
