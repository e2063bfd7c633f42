//! Parquet files of a dataset folder (the Hugging Face layout `data/<split>-*.parquet`), read row
//! group by row group with only the columns asked for, and cell accessors that accept the Arrow
//! types Hugging Face writes (utf8 or large/view strings, lists, f32/f64/int numbers, image
//! structs `{bytes, path}`).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use crate::{DataError, Result};

/// The parquet files of a folder and their row groups (footers only).
#[derive(Debug)]
pub struct ParquetFiles {
    pub files: Vec<PathBuf>,
    /// (file, row group, rows, first global row).
    groups: Vec<(usize, usize, usize, usize)>,
    rows: usize,
}

pub(crate) fn bad(path: &Path, reason: impl std::fmt::Display) -> DataError {
    DataError::Dataset {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// The most rows decoded in one batch of a row group.
const MAX_BATCH_ROWS: usize = 1 << 16;

/// Deepest nesting of structs and containers accepted in a footer (parquet's own metadata nests
/// about 6 deep).
const MAX_FOOTER_DEPTH: usize = 64;

/// Checks a file's footer (thrift compact protocol) before the parquet crate reads it. The
/// crate reads each field of its metadata by field id, whatever wire type the bytes declare, and
/// sizes a vector by a list's claimed length before reading it: a footer of the fuzzer's made it
/// allocate terabytes (an i32 field read as the schema's list), another spent 34 s of CPU
/// (fuzz/regressions/parquet/timeout-2313d6a8ee27c1). So every field the format defines must carry
/// the format's wire type (lists their element type), every value must lie within the footer,
/// nesting is at most [`MAX_FOOTER_DEPTH`], and no container may claim more elements than it has
/// bytes for (each element takes one at least). The walk is linear in the footer's bytes.
pub(crate) fn check_footer(file: &mut File) -> std::result::Result<(), String> {
    use std::io::{Read, Seek, SeekFrom};
    let len = file.metadata().map_err(|e| e.to_string())?.len();
    if len < 12 {
        return Err(format!("{len} bytes: too short for a parquet file"));
    }
    let mut tail = [0u8; 8];
    file.seek(SeekFrom::End(-8))
        .and_then(|_| file.read_exact(&mut tail))
        .map_err(|e| e.to_string())?;
    if &tail[4..] != b"PAR1" {
        return Err("no PAR1 magic at the end".into());
    }
    let footer = u64::from(u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]));
    if footer + 12 > len {
        return Err(format!("a footer of {footer} bytes in a file of {len}"));
    }
    let mut bytes = vec![0u8; footer as usize];
    file.seek(SeekFrom::End(-8 - footer as i64))
        .and_then(|_| file.read_exact(&mut bytes))
        .map_err(|e| e.to_string())?;
    file.seek(SeekFrom::Start(0)).map_err(|e| e.to_string())?;
    let mut walk = Thrift {
        bytes: &bytes,
        at: 0,
        ran_out: false,
    };
    walk.value(STRUCT, Some(&FILE_METADATA), "FileMetaData", 0)
}

/// The thrift types of parquet's metadata (parquet.thrift), as far as the crate reads them.
enum Ty {
    Bool,
    Byte,
    I16,
    I32,
    I64,
    Double,
    Binary,
    List(&'static Ty),
    Struct(&'static str, &'static [(i16, Ty)]),
}

const STRUCT: u8 = 12;

impl Ty {
    /// Whether a value of compact wire type `kind` is one of this type.
    fn accepts(&self, kind: u8) -> bool {
        kind == match self {
            Ty::Bool => return kind == 1 || kind == 2,
            Ty::Byte => 3,
            Ty::I16 => 4,
            Ty::I32 => 5,
            Ty::I64 => 6,
            Ty::Double => 7,
            Ty::Binary => 8,
            Ty::List(_) => 9,
            Ty::Struct(..) => STRUCT,
        }
    }
}

const EMPTY: Ty = Ty::Struct("(empty)", &[]);
const KEY_VALUE: Ty = Ty::Struct("KeyValue", &[(1, Ty::Binary), (2, Ty::Binary)]);
const TIME_UNIT: Ty = Ty::Struct("TimeUnit", &[(1, EMPTY), (2, EMPTY), (3, EMPTY)]);
const LOGICAL_TYPE: Ty = Ty::Struct(
    "LogicalType",
    &[
        (1, EMPTY),
        (2, EMPTY),
        (3, EMPTY),
        (4, EMPTY),
        (5, Ty::Struct("DecimalType", &[(1, Ty::I32), (2, Ty::I32)])),
        (6, EMPTY),
        (7, Ty::Struct("TimeType", &[(1, Ty::Bool), (2, TIME_UNIT)])),
        (
            8,
            Ty::Struct("TimestampType", &[(1, Ty::Bool), (2, TIME_UNIT)]),
        ),
        (10, Ty::Struct("IntType", &[(1, Ty::Byte), (2, Ty::Bool)])),
        (11, EMPTY),
        (12, EMPTY),
        (13, EMPTY),
        (14, EMPTY),
        (15, EMPTY),
        (16, Ty::Struct("VariantType", &[(1, Ty::Byte)])),
        (17, Ty::Struct("GeometryType", &[(1, Ty::Binary)])),
        (
            18,
            Ty::Struct("GeographyType", &[(1, Ty::Binary), (2, Ty::I32)]),
        ),
    ],
);
const SCHEMA_ELEMENT: Ty = Ty::Struct(
    "SchemaElement",
    &[
        (1, Ty::I32),
        (2, Ty::I32),
        (3, Ty::I32),
        (4, Ty::Binary),
        (5, Ty::I32),
        (6, Ty::I32),
        (7, Ty::I32),
        (8, Ty::I32),
        (9, Ty::I32),
        (10, LOGICAL_TYPE),
    ],
);
const STATISTICS: Ty = Ty::Struct(
    "Statistics",
    &[
        (1, Ty::Binary),
        (2, Ty::Binary),
        (3, Ty::I64),
        (4, Ty::I64),
        (5, Ty::Binary),
        (6, Ty::Binary),
        (7, Ty::Bool),
        (8, Ty::Bool),
    ],
);
const COLUMN_META_DATA: Ty = Ty::Struct(
    "ColumnMetaData",
    &[
        (1, Ty::I32),
        (2, Ty::List(&Ty::I32)),
        (3, Ty::List(&Ty::Binary)),
        (4, Ty::I32),
        (5, Ty::I64),
        (6, Ty::I64),
        (7, Ty::I64),
        (8, Ty::List(&KEY_VALUE)),
        (9, Ty::I64),
        (10, Ty::I64),
        (11, Ty::I64),
        (12, STATISTICS),
        (
            13,
            Ty::List(&Ty::Struct(
                "PageEncodingStats",
                &[(1, Ty::I32), (2, Ty::I32), (3, Ty::I32)],
            )),
        ),
        (14, Ty::I64),
        (15, Ty::I32),
        (
            16,
            Ty::Struct(
                "SizeStatistics",
                &[
                    (1, Ty::I64),
                    (2, Ty::List(&Ty::I64)),
                    (3, Ty::List(&Ty::I64)),
                ],
            ),
        ),
        (
            17,
            Ty::Struct(
                "GeospatialStatistics",
                &[
                    (
                        1,
                        Ty::Struct(
                            "BoundingBox",
                            &[
                                (1, Ty::Double),
                                (2, Ty::Double),
                                (3, Ty::Double),
                                (4, Ty::Double),
                                (5, Ty::Double),
                                (6, Ty::Double),
                                (7, Ty::Double),
                                (8, Ty::Double),
                            ],
                        ),
                    ),
                    (2, Ty::List(&Ty::I32)),
                ],
            ),
        ),
    ],
);
const COLUMN_CHUNK: Ty = Ty::Struct(
    "ColumnChunk",
    &[
        (1, Ty::Binary),
        (2, Ty::I64),
        (3, COLUMN_META_DATA),
        (4, Ty::I64),
        (5, Ty::I32),
        (6, Ty::I64),
        (7, Ty::I32),
        (
            8,
            Ty::Struct(
                "ColumnCryptoMetaData",
                &[
                    (1, EMPTY),
                    (
                        2,
                        Ty::Struct(
                            "EncryptionWithColumnKey",
                            &[(1, Ty::List(&Ty::Binary)), (2, Ty::Binary)],
                        ),
                    ),
                ],
            ),
        ),
        (9, Ty::Binary),
    ],
);
const ROW_GROUP: Ty = Ty::Struct(
    "RowGroup",
    &[
        (1, Ty::List(&COLUMN_CHUNK)),
        (2, Ty::I64),
        (3, Ty::I64),
        (
            4,
            Ty::List(&Ty::Struct(
                "SortingColumn",
                &[(1, Ty::I32), (2, Ty::Bool), (3, Ty::Bool)],
            )),
        ),
        (5, Ty::I64),
        (6, Ty::I64),
        (7, Ty::I16),
    ],
);
const AES: Ty = Ty::Struct("AesGcm", &[(1, Ty::Binary), (2, Ty::Binary), (3, Ty::Bool)]);
const FILE_METADATA: Ty = Ty::Struct(
    "FileMetaData",
    &[
        (1, Ty::I32),
        (2, Ty::List(&SCHEMA_ELEMENT)),
        (3, Ty::I64),
        (4, Ty::List(&ROW_GROUP)),
        (5, Ty::List(&KEY_VALUE)),
        (6, Ty::Binary),
        (7, Ty::List(&Ty::Struct("ColumnOrder", &[(1, EMPTY)]))),
        (8, Ty::Struct("EncryptionAlgorithm", &[(1, AES), (2, AES)])),
        (9, Ty::Binary),
    ],
);

/// A compact-protocol integer's value from its zigzag varint.
fn zigzag(z: u64) -> i64 {
    (z >> 1) as i64 ^ -((z & 1) as i64)
}

/// A walk over thrift compact-protocol values that reads nothing into memory.
struct Thrift<'a> {
    bytes: &'a [u8],
    at: usize,
    /// Set when a value was cut off by the end of `bytes` (a page header read in part is read
    /// again with more bytes).
    ran_out: bool,
}

impl Thrift<'_> {
    fn byte(&mut self) -> std::result::Result<u8, String> {
        let Some(&b) = self.bytes.get(self.at) else {
            self.ran_out = true;
            return Err(format!("the bytes end inside a value (byte {})", self.at));
        };
        self.at += 1;
        Ok(b)
    }

    fn varint(&mut self) -> std::result::Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..70).step_by(7) {
            let b = self.byte()?;
            v |= u64::from(b & 0x7f) << shift.min(63);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!("an overlong varint at byte {}", self.at))
    }

    /// A zigzag integer of compact wire type `kind` (4: i16, 5: i32, 6: i64), within its type's
    /// range (the parquet crate would cut a longer one to the type's bits: an i32 of
    /// -2,818,572,288 read as 1.4 GB).
    fn int(&mut self, kind: u8) -> std::result::Result<i64, String> {
        let at = self.at;
        let v = zigzag(self.varint()?);
        let fits = match kind {
            4 => i16::try_from(v).is_ok(),
            5 => i32::try_from(v).is_ok(),
            _ => true,
        };
        if !fits {
            return Err(format!(
                "the integer {v} at byte {at} is out of its type's range"
            ));
        }
        Ok(v)
    }

    fn left(&self) -> u64 {
        (self.bytes.len() - self.at) as u64
    }

    fn skip(&mut self, n: u64) -> std::result::Result<(), String> {
        if n > self.left() {
            self.ran_out = true;
            return Err(format!(
                "a value of {n} bytes at byte {} of {}",
                self.at,
                self.bytes.len()
            ));
        }
        self.at += n as usize;
        Ok(())
    }

    /// `n` elements need `n` bytes at least.
    fn count(&mut self, n: u64, what: &str) -> std::result::Result<u64, String> {
        if n > self.left() {
            self.ran_out = true;
            return Err(format!(
                "{what}: {n} elements with {} bytes left (byte {})",
                self.left(),
                self.at
            ));
        }
        Ok(n)
    }

    /// One element of a container: a bool takes a byte there.
    fn element(
        &mut self,
        kind: u8,
        expect: Option<&Ty>,
        what: &str,
        depth: usize,
    ) -> std::result::Result<(), String> {
        match kind {
            1 | 2 => self.skip(1),
            _ => self.value(kind, expect, what, depth),
        }
    }

    /// One value of compact wire type `kind`, of the format's type `expect` where it has one.
    fn value(
        &mut self,
        kind: u8,
        expect: Option<&Ty>,
        what: &str,
        depth: usize,
    ) -> std::result::Result<(), String> {
        if depth > MAX_FOOTER_DEPTH {
            return Err(format!(
                "{what}: nested deeper than {MAX_FOOTER_DEPTH} (byte {})",
                self.at
            ));
        }
        if let Some(t) = expect {
            if !t.accepts(kind) {
                return Err(format!(
                    "{what}: wire type {kind} where the format has another (byte {})",
                    self.at
                ));
            }
        }
        match kind {
            // Booleans of a struct's field live in its header.
            1 | 2 => Ok(()),
            3 => self.skip(1),
            4..=6 => self.int(kind).map(drop),
            7 => self.skip(8),
            8 => {
                let n = self.varint()?;
                self.skip(n)
            }
            9 | 10 => {
                let h = self.byte()?;
                let n = match h >> 4 {
                    15 => self.varint()?,
                    n => u64::from(n),
                };
                let n = self.count(n, what)?;
                let elem = h & 0x0f;
                let inner = match expect {
                    Some(Ty::List(inner)) => Some(*inner),
                    _ => None,
                };
                if let Some(t) = inner {
                    if n > 0 && !t.accepts(elem) {
                        return Err(format!(
                            "{what}: elements of wire type {elem} where the format has another (byte {})",
                            self.at
                        ));
                    }
                }
                for _ in 0..n {
                    self.element(elem, inner, what, depth + 1)?;
                }
                Ok(())
            }
            11 => {
                let n = self.varint()?;
                if n == 0 {
                    return Ok(());
                }
                let n = self.count(n.saturating_mul(2), what)? / 2;
                let kv = self.byte()?;
                for _ in 0..n {
                    self.element(kv >> 4, None, what, depth + 1)?;
                    self.element(kv & 0x0f, None, what, depth + 1)?;
                }
                Ok(())
            }
            STRUCT => {
                let fields: &[(i16, Ty)] = match expect {
                    Some(Ty::Struct(_, f)) => f,
                    _ => &[],
                };
                let name = match expect {
                    Some(Ty::Struct(s, _)) => s,
                    _ => what,
                };
                let mut id: i64 = 0;
                while let Some(kind) = self.field(&mut id)? {
                    self.field_value(fields, name, id, kind, depth + 1)?;
                }
                Ok(())
            }
            k => Err(format!(
                "{what}: unknown thrift type {k} at byte {}",
                self.at
            )),
        }
    }

    /// A struct field's header: its wire type, with `id` advanced to its id; `None` at the
    /// struct's end.
    fn field(&mut self, id: &mut i64) -> std::result::Result<Option<u8>, String> {
        let h = self.byte()?;
        if h == 0 {
            return Ok(None);
        }
        *id = match h >> 4 {
            0 => zigzag(self.varint()?),
            delta => *id + i64::from(delta),
        };
        Ok(Some(h & 0x0f))
    }

    /// The value of field `id` of struct `name`, checked against the format's type for it.
    fn field_value(
        &mut self,
        fields: &[(i16, Ty)],
        name: &str,
        id: i64,
        kind: u8,
        depth: usize,
    ) -> std::result::Result<(), String> {
        let field = fields.iter().find(|(f, _)| i64::from(*f) == id);
        let what = match field {
            Some(_) => format!("{name} field {id}"),
            None => name.to_string(),
        };
        self.value(kind, field.map(|(_, t)| t), &what, depth)
    }

    /// One PageHeader, checked as [`Thrift::value`] checks the footer; returns its
    /// `uncompressed_page_size` and `compressed_page_size` (fields 2 and 3; the second is the
    /// bytes of the page after the header).
    fn page_header(&mut self) -> std::result::Result<(i64, i64), String> {
        let mut id: i64 = 0;
        let mut sizes = [None, None];
        while let Some(kind) = self.field(&mut id)? {
            match id {
                2 | 3 if kind == 5 => sizes[id as usize - 2] = Some(self.int(kind)?),
                _ => self.field_value(PAGE_HEADER, "PageHeader", id, kind, 1)?,
            }
        }
        match sizes {
            [Some(u), Some(c)] => Ok((u, c)),
            _ => Err(
                "PageHeader: no uncompressed_page_size or compressed_page_size (fields 2, 3)"
                    .into(),
            ),
        }
    }
}

/// PageHeader's fields (parquet.thrift); field 3 (compressed_page_size) is read by
/// [`Thrift::page_header`] itself.
const PAGE_HEADER: &[(i16, Ty)] = &[
    (1, Ty::I32),
    (2, Ty::I32),
    (3, Ty::I32),
    (4, Ty::I32),
    (
        5,
        Ty::Struct(
            "DataPageHeader",
            &[
                (1, Ty::I32),
                (2, Ty::I32),
                (3, Ty::I32),
                (4, Ty::I32),
                (5, STATISTICS),
            ],
        ),
    ),
    (6, EMPTY),
    (
        7,
        Ty::Struct(
            "DictionaryPageHeader",
            &[(1, Ty::I32), (2, Ty::I32), (3, Ty::Bool)],
        ),
    ),
    (
        8,
        Ty::Struct(
            "DataPageHeaderV2",
            &[
                (1, Ty::I32),
                (2, Ty::I32),
                (3, Ty::I32),
                (4, Ty::I32),
                (5, Ty::I32),
                (6, Ty::I32),
                (7, Ty::Bool),
                (8, STATISTICS),
            ],
        ),
    ),
];

/// Bytes read first for a page header (read again with twice as many, up to the end of its
/// column chunk, when a value runs past them).
const PAGE_HEADER_PROBE: u64 = 4096;

/// The most a page of `codec` can grow when decompressed, where the format bounds it: zstd's
/// densest block (RLE: 4 bytes for a 128 KiB block) and snappy's (a 3-byte copy for 64 bytes),
/// rounded up; an uncompressed page is its own size. Other codecs are not built in (the
/// parquet crate refuses their pages).
fn max_expansion(codec: parquet::basic::Compression) -> Option<i64> {
    use parquet::basic::Compression;
    match codec {
        Compression::UNCOMPRESSED => Some(1),
        Compression::SNAPPY => Some(32),
        Compression::ZSTD(_) => Some(32_768),
        _ => None,
    }
}

/// Walks the page headers of one column chunk as the parquet crate will read them (from the
/// dictionary page, or the first data page, through the chunk's compressed size, each page
/// after the previous one's `compressed_page_size`), checking each as the footer is checked: the
/// crate skips a page header's unknown fields by the counts they claim
/// (fuzz/regressions/parquet/timeout-82da2ae2f3859b kept it busy for 47 s of CPU), and it
/// allocates the `uncompressed_page_size` a header claims before decompressing (1.4 GB for a
/// 1.3 KB file, fuzz/regressions/parquet/timeout-ff6719a093c3dd), so that size must be one the
/// codec can produce from the page's bytes.
fn check_pages(
    file: &mut File,
    file_len: u64,
    chunk: &parquet::file::metadata::ColumnChunkMetaData,
) -> std::result::Result<(), String> {
    use std::io::{Read, Seek, SeekFrom};
    let start = chunk
        .dictionary_page_offset()
        .unwrap_or(chunk.data_page_offset());
    let size = chunk.compressed_size();
    let end = u64::try_from(start)
        .ok()
        .zip(u64::try_from(size).ok())
        .and_then(|(s, n)| s.checked_add(n))
        .filter(|&e| e <= file_len)
        .ok_or_else(|| {
            format!("its pages at byte {start}, {size} bytes, in a file of {file_len}")
        })?;
    let mut at = start as u64;
    let mut buf = Vec::new();
    while at < end {
        let rest = end - at;
        let mut want = PAGE_HEADER_PROBE.min(rest);
        let (header, page) = loop {
            buf.resize(want as usize, 0);
            file.seek(SeekFrom::Start(at))
                .and_then(|_| file.read_exact(&mut buf))
                .map_err(|e| e.to_string())?;
            let mut walk = Thrift {
                bytes: &buf,
                at: 0,
                ran_out: false,
            };
            match walk.page_header() {
                Ok((unpacked, page)) => {
                    let most =
                        max_expansion(chunk.compression()).map(|r| r.saturating_mul(page.max(0)));
                    if unpacked < 0 || most.is_some_and(|m| unpacked > m) {
                        return Err(format!(
                            "the page at byte {at} claims {unpacked} bytes uncompressed from {page} bytes of {}",
                            chunk.compression()
                        ));
                    }
                    break (walk.at as u64, page);
                }
                Err(_) if walk.ran_out && want < rest => want = want.saturating_mul(2).min(rest),
                Err(e) => return Err(format!("the page header at byte {at}: {e}")),
            }
        };
        at = u64::try_from(page)
            .ok()
            .and_then(|p| p.checked_add(header))
            .filter(|&n| n <= rest)
            .map(|n| at + n)
            .ok_or_else(|| {
                format!(
                    "the page at byte {at} claims {page} bytes with {} left in its column chunk",
                    rest - header
                )
            })?;
    }
    Ok(())
}

impl ParquetFiles {
    /// `dir/data/*.parquet` (the Hugging Face layout), else `dir/*.parquet`; sorted by name.
    /// `split` keeps the files whose name starts with `<split>-` (or `<split>.`).
    pub fn open(dir: &Path, split: Option<&str>) -> Result<Self> {
        let data = dir.join("data");
        let folder = if data.is_dir() {
            data
        } else {
            dir.to_path_buf()
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(&folder)
            .map_err(|e| bad(&folder, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
            .filter(|p| {
                let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
                split.is_none_or(|s| {
                    name.starts_with(&format!("{s}-")) || name.starts_with(&format!("{s}."))
                })
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(bad(
                &folder,
                format!(
                    "no {}parquet files",
                    split.map(|s| format!("{s}-*.")).unwrap_or_default()
                ),
            ));
        }
        let mut groups = Vec::new();
        let mut rows: usize = 0;
        for (fi, f) in files.iter().enumerate() {
            let mut file = File::open(f).map_err(|e| bad(f, e))?;
            check_footer(&mut file).map_err(|e| bad(f, format!("malformed footer ({e})")))?;
            let b = super::third_party(|| ParquetRecordBatchReaderBuilder::try_new(file))
                .map_err(|p| bad(f, format!("malformed footer ({p})")))?
                .map_err(|e| bad(f, e))?;
            for (gi, g) in b.metadata().row_groups().iter().enumerate() {
                let n = usize::try_from(g.num_rows().max(0)).unwrap_or(usize::MAX);
                groups.push((fi, gi, n, rows));
                rows = rows.checked_add(n).ok_or_else(|| {
                    bad(f, format!("row group {gi}: {n} rows overflow the count"))
                })?;
            }
        }
        Ok(Self {
            files,
            groups,
            rows,
        })
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn n_groups(&self) -> usize {
        self.groups.len()
    }

    /// Row group of a global row and the row's offset in it.
    pub fn locate(&self, row: usize) -> Option<(usize, usize)> {
        let g = self.groups.partition_point(|g| g.3 + g.2 <= row);
        let grp = self.groups.get(g)?;
        (row >= grp.3).then_some((g, row - grp.3))
    }

    /// The named columns of one row group, as one batch. Missing columns are an error naming
    /// the file, unless listed in `optional`.
    pub fn read_group(&self, g: usize, columns: &[&str], optional: &[&str]) -> Result<RecordBatch> {
        let path = &self.files[self.groups[g].0];
        super::third_party(|| self.read_group_unguarded(g, columns, optional)).unwrap_or_else(|p| {
            Err(bad(
                path,
                format!("the parquet reader failed on malformed data in row group {g} ({p})"),
            ))
        })
    }

    fn read_group_unguarded(
        &self,
        g: usize,
        columns: &[&str],
        optional: &[&str],
    ) -> Result<RecordBatch> {
        let (fi, gi, n, _) = self.groups[g];
        let path = &self.files[fi];
        let file = File::open(path).map_err(|e| bad(path, e))?;
        let b = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(path, e))?;
        let schema = b.schema().clone();
        let mut roots = Vec::new();
        for c in columns.iter().chain(optional) {
            match schema.index_of(c) {
                Ok(i) => roots.push(i),
                Err(_) if optional.contains(c) => {}
                Err(_) => {
                    return Err(bad(
                        path,
                        format!(
                            "no column {c:?} (columns: {})",
                            schema
                                .fields()
                                .iter()
                                .map(|f| f.name().as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ))
                }
            }
        }
        let mask = ProjectionMask::roots(b.parquet_schema(), roots);
        if let Some(group) = b.metadata().row_groups().get(gi) {
            let mut raw = File::open(path).map_err(|e| bad(path, e))?;
            let len = raw.metadata().map_err(|e| bad(path, e))?.len();
            for (i, chunk) in group.columns().iter().enumerate() {
                if mask.leaf_included(i) {
                    check_pages(&mut raw, len, chunk).map_err(|e| {
                        bad(
                            path,
                            format!(
                                "row group {gi}, column {}: malformed pages ({e})",
                                chunk.column_path()
                            ),
                        )
                    })?;
                }
            }
        }
        let reader = b
            .with_projection(mask)
            .with_row_groups(vec![gi])
            // The footer's row count sizes the batch only up to a bound: it is the file's word.
            .with_batch_size(n.clamp(1, MAX_BATCH_ROWS))
            .build()
            .map_err(|e| bad(path, e))?;
        let mut batches = Vec::new();
        for batch in reader {
            batches.push(batch.map_err(|e| bad(path, e))?);
        }
        let read: usize = batches.iter().map(|b| b.num_rows()).sum();
        if read != n {
            return Err(bad(
                path,
                format!("row group {gi}: the footer says {n} rows, the data holds {read}"),
            ));
        }
        match batches.len() {
            0 => Ok(RecordBatch::new_empty(Arc::new(
                schema.project(&[]).map_err(|e| bad(path, e))?,
            ))),
            1 => Ok(batches.remove(0)),
            _ => {
                let s = batches[0].schema();
                arrow_select::concat::concat_batches(&s, &batches).map_err(|e| bad(path, e))
            }
        }
    }

    pub fn file_of_group(&self, g: usize) -> &Path {
        &self.files[self.groups[g].0]
    }
}

pub fn string_at(a: &dyn Array, i: usize) -> Option<String> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::Utf8 => Some(a.as_string::<i32>().value(i).to_string()),
        DataType::LargeUtf8 => Some(a.as_string::<i64>().value(i).to_string()),
        DataType::Utf8View => Some(a.as_string_view().value(i).to_string()),
        _ => None,
    }
}

/// The element array of a list cell.
pub fn list_at(a: &dyn Array, i: usize) -> Option<ArrayRef> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::List(_) => Some(a.as_list::<i32>().value(i)),
        DataType::LargeList(_) => Some(a.as_list::<i64>().value(i)),
        DataType::FixedSizeList(_, _) => Some(a.as_fixed_size_list().value(i)),
        _ => None,
    }
}

pub fn strings(a: &dyn Array) -> Vec<String> {
    (0..a.len()).filter_map(|i| string_at(a, i)).collect()
}

/// Every value of a numeric array as f64 (f32 values widened, as numpy does).
pub fn numbers(a: &dyn Array) -> Option<Vec<f64>> {
    Some(match a.data_type() {
        DataType::Float64 => a.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Float32 => a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Int64 => a
            .as_primitive::<Int64Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Int32 => a
            .as_primitive::<Int32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        _ => return None,
    })
}

/// The bytes of a binary cell or of an image struct's `bytes` field (HF `Image()` columns).
pub fn bytes_at(a: &dyn Array, i: usize) -> Option<Vec<u8>> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::Binary => Some(a.as_binary::<i32>().value(i).to_vec()),
        DataType::LargeBinary => Some(a.as_binary::<i64>().value(i).to_vec()),
        DataType::BinaryView => Some(a.as_binary_view().value(i).to_vec()),
        DataType::Struct(_) => bytes_at(a.as_struct().column_by_name("bytes")?.as_ref(), i),
        _ => None,
    }
}

/// The last row group read (random access hits the same group often enough, and one batch of
/// memory bounds it).
#[derive(Debug, Default)]
pub struct GroupCache(std::sync::Mutex<Option<(usize, Arc<RecordBatch>)>>);

impl GroupCache {
    /// Group `g` from the cache, else read by `read` and kept.
    pub fn get_or_read(
        &self,
        g: usize,
        read: impl FnOnce() -> Result<RecordBatch>,
    ) -> Result<Arc<RecordBatch>> {
        if let Ok(c) = self.0.lock() {
            if let Some((_, b)) = c.as_ref().filter(|(cg, _)| *cg == g) {
                return Ok(b.clone());
            }
        }
        let b = Arc::new(read()?);
        if let Ok(mut c) = self.0.lock() {
            *c = Some((g, b.clone()));
        }
        Ok(b)
    }
}

/// Where a row's image is.
#[derive(Debug, Clone, PartialEq)]
pub enum RowImage {
    /// Encoded image bytes stored in the row (HF `Image()` or binary column).
    Bytes(Vec<u8>),
    /// A URL (fetched by `graspmolmo-train fetch-images`), with its sha256 when the set gives one.
    Url { url: String, sha256: Option<String> },
}

/// A question/answer parquet set with configurable column names (the academic VQA sets):
/// `image` holds the image bytes or its URL.
#[derive(Debug)]
pub struct QaSet {
    files: ParquetFiles,
    pub question: String,
    pub answer: String,
    pub image: String,
    pub sha256: String,
    cache: GroupCache,
}

/// One question/answer row.
#[derive(Debug, Clone, PartialEq)]
pub struct QaRow {
    pub question: String,
    /// A string answer, or the first of a list of answers.
    pub answer: String,
    pub image: RowImage,
}

impl QaSet {
    pub fn open(
        dir: &Path,
        split: Option<&str>,
        question: &str,
        answer: &str,
        image: &str,
    ) -> Result<Self> {
        Ok(Self {
            files: ParquetFiles::open(dir, split)?,
            question: question.into(),
            answer: answer.into(),
            image: image.into(),
            sha256: "image_sha256".into(),
            cache: GroupCache::default(),
        })
    }

    pub fn len(&self) -> usize {
        self.files.rows()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn files(&self) -> &ParquetFiles {
        &self.files
    }

    pub fn row(&self, index: usize) -> Result<QaRow> {
        let (g, i) = self.files.locate(index).ok_or_else(|| {
            bad(
                &self.files.files[0],
                format!("row {index} of {}", self.len()),
            )
        })?;
        let cols = [
            self.question.as_str(),
            self.answer.as_str(),
            self.image.as_str(),
        ];
        let b = self.cache.get_or_read(g, || {
            self.files.read_group(g, &cols, &[self.sha256.as_str()])
        })?;
        let path = self.files.file_of_group(g).to_path_buf();
        let err = |what: &str| bad(&path, format!("row {index}: {what}"));
        let get = |name: &str| b.column_by_name(name).cloned();
        let q = get(&self.question)
            .and_then(|c| string_at(c.as_ref(), i))
            .ok_or_else(|| err(&format!("{} is not a string", self.question)))?;
        let a_col = get(&self.answer).ok_or_else(|| err(&format!("no {}", self.answer)))?;
        let answer = string_at(a_col.as_ref(), i)
            .or_else(|| {
                list_at(a_col.as_ref(), i).and_then(|l| strings(l.as_ref()).into_iter().next())
            })
            .ok_or_else(|| {
                err(&format!(
                    "{} is not a string or a list of strings",
                    self.answer
                ))
            })?;
        let img = get(&self.image).ok_or_else(|| err(&format!("no {}", self.image)))?;
        let image = match bytes_at(img.as_ref(), i) {
            Some(bytes) => RowImage::Bytes(bytes),
            None => RowImage::Url {
                url: string_at(img.as_ref(), i).ok_or_else(|| {
                    err(&format!(
                        "{} holds neither image bytes nor a URL",
                        self.image
                    ))
                })?,
                sha256: get(&self.sha256).and_then(|c| string_at(c.as_ref(), i)),
            },
        };
        Ok(QaRow {
            question: q,
            answer,
            image,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::datasets::pixmo::{PixmoKind, PixmoSet};

    #[test]
    fn footers_and_pages_the_parquet_reader_panics_or_stalls_on_are_errors_naming_the_file() {
        // Found by the `parquet` target (docs/fuzzing.md): footers whose thrift the parquet
        // crate unwraps, or whose sizes overflow its allocations (panics inside it that reached
        // the caller before the guard); a footer and a page header whose claimed counts kept
        // its thrift decoder busy for 34 s and 47 s; a page header claiming 1.4 GB uncompressed
        // from a kilobyte, which it allocated. The first kind is refused on open, the pages
        // when the rows are read (as the fuzz target reads them).
        let pages = ["timeout-82da2ae2f3859b", "timeout-ff6719a093c3dd"];
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/regressions/parquet");
        let mut found: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .collect();
        found.sort();
        let names: Vec<_> = found
            .iter()
            .filter_map(|p| p.file_name()?.to_str().map(String::from))
            .collect();
        assert!(found.len() >= 6, "{names:?}");
        for p in pages {
            assert!(names.iter().any(|n| n == p), "{p} missing from {names:?}");
        }
        for case in found {
            let bytes = std::fs::read(&case).unwrap();
            let dir = tempfile::tempdir().unwrap();
            std::fs::create_dir_all(dir.path().join("data")).unwrap();
            let file = dir.path().join("data/train-00000-of-00001.parquet");
            // The first byte chose the reader (a PixMo kind, or 6: question/answer rows).
            std::fs::write(&file, &bytes[1..]).unwrap();
            let which = bytes[0] as usize % 7;
            let name = case.file_name().unwrap().to_string_lossy().to_string();
            let msg = if which == 6 {
                QaSet::open(dir.path(), Some("train"), "question", "answer", "image")
                    .and_then(|set| set.row(0).map(drop))
            } else {
                let kind = PixmoKind::parse(PixmoKind::NAMES[which]).unwrap();
                PixmoSet::open(kind, dir.path(), Some("train")).and_then(|set| set.row(0).map(drop))
            }
            .unwrap_err()
            .to_string();
            assert!(
                msg.contains("train-00000-of-00001.parquet"),
                "{name}: {msg}"
            );
            let expected = if pages.contains(&name.as_str()) {
                "malformed pages"
            } else {
                "malformed footer"
            };
            assert!(msg.contains(expected), "{name}: {msg}");
        }
    }

    /// A question/answer shard of `rows` rows written by the parquet crate itself, without
    /// dictionaries (so the first page is a data page), in `codec`.
    fn qa_shard(rows: usize, codec: parquet::basic::Compression) -> Vec<u8> {
        use arrow_array::StringArray;
        use parquet::arrow::ArrowWriter;
        use parquet::file::properties::WriterProperties;
        let column =
            |text: &str| -> ArrayRef { Arc::new(StringArray::from(vec![text.to_string(); rows])) };
        let batch = RecordBatch::try_from_iter([
            ("question", column("which is the handle?")),
            ("answer", column("the mug's")),
            ("image", column("http://x/a.jpg")),
        ])
        .unwrap();
        let props = WriterProperties::builder()
            .set_dictionary_enabled(false)
            .set_compression(codec)
            .build();
        let mut out = Vec::new();
        let mut w = ArrowWriter::try_new(&mut out, batch.schema(), Some(props)).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
        out
    }

    fn qa_set(bytes: &[u8]) -> (tempfile::TempDir, Result<QaSet>) {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("data")).unwrap();
        std::fs::write(dir.path().join("data/train-00000-of-00001.parquet"), bytes).unwrap();
        let set = QaSet::open(dir.path(), Some("train"), "question", "answer", "image");
        (dir, set)
    }

    #[test]
    fn a_page_claiming_more_bytes_than_its_codec_can_produce_is_refused_before_it_is_read() {
        use parquet::basic::{Compression, ZstdLevel};
        // Files the crate writes pass the page check, a highly compressible zstd column
        // included (2 x 100,000 repeated strings).
        for (rows, codec) in [
            (3, Compression::UNCOMPRESSED),
            (3, Compression::SNAPPY),
            (100_000, Compression::ZSTD(ZstdLevel::try_new(19).unwrap())),
        ] {
            let (_dir, set) = qa_set(&qa_shard(rows, codec));
            let set = set.unwrap();
            assert_eq!(set.len(), rows);
            let row = set.row(rows - 1).unwrap();
            assert_eq!(row.answer, "the mug's", "{codec}");
        }
        // The first page header follows the magic: field 1 (the page type), then field 2, the
        // uncompressed size, which for an uncompressed page equals field 3's. One more byte
        // than the page holds (the same varint length) is refused, naming the column.
        let mut bytes = qa_shard(1, Compression::UNCOMPRESSED);
        assert_eq!(&bytes[4..7], &[0x15, 0x00, 0x15], "a data page's header");
        let (z, len) = (bytes[7], 1);
        assert!(z < 0x7e, "a one-byte size: {z:#x}");
        assert_eq!(bytes[7 + len], 0x15, "field 3 next");
        assert_eq!(bytes[8 + len], z, "uncompressed = compressed");
        bytes[7] = z + 2;
        let (_dir, set) = qa_set(&bytes);
        let msg = set.unwrap().row(0).unwrap_err().to_string();
        assert!(
            msg.contains("column \"question\": malformed pages"),
            "{msg}"
        );
        assert!(
            msg.contains(&format!(
                "claims {} bytes uncompressed from {}",
                z / 2 + 1,
                z / 2
            )),
            "{msg}"
        );
    }

    #[test]
    fn shards_pyarrow_writes_pass_the_checks_and_read_back_as_written() {
        // tests/fixtures/datasets/parquet/make.py: dictionary pages, data pages v1 and v2, page
        // statistics and indexes, checksums, nulls, many pages and row groups, three codecs.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/datasets/parquet");
        let expected: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("expected.json")).unwrap()).unwrap();
        let files = expected["files"].as_object().unwrap();
        assert_eq!(files.len(), 4);
        for (name, file) in files {
            let (_tmp, set) = qa_set(&std::fs::read(dir.join(format!("{name}.parquet"))).unwrap());
            let set = set.unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(set.len() as u64, file["rows"].as_u64().unwrap(), "{name}");
            for (i, row) in expected["rows"].as_object().unwrap() {
                let got = set.row(i.parse().unwrap());
                match row["answer"].as_str() {
                    Some(answer) => {
                        let got = got.unwrap_or_else(|e| panic!("{name} row {i}: {e}"));
                        assert_eq!(got.answer, answer, "{name} row {i}");
                        assert_eq!(got.question, row["question"].as_str().unwrap());
                        let url = match got.image {
                            RowImage::Url { url, .. } => url,
                            RowImage::Bytes(_) => panic!("{name} row {i}: bytes"),
                        };
                        assert_eq!(url, row["image"].as_str().unwrap());
                    }
                    // A null answer is the row's error, after its pages were read.
                    None => {
                        let msg = got.unwrap_err().to_string();
                        assert!(
                            msg.contains("answer is not a string"),
                            "{name} row {i}: {msg}"
                        );
                    }
                }
            }
        }
    }
}
