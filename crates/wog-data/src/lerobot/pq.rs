//! Parquet reading helpers over the Apache arrow/parquet crates: whole columns as flat f32/i64/strings.

use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::*;
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};
use parquet::arrow::ProjectionMask;

use crate::error::{file_err, Result};

/// Read the named top-level columns (all when `cols` is None) of a parquet file, optionally a row range.
pub fn read(path: &Path, cols: Option<&[&str]>, rows: Option<(usize, usize)>) -> Result<Vec<RecordBatch>> {
    if !path.exists() {
        return Err(file_err(path, "parquet file missing"));
    }
    let f = File::open(path).map_err(|e| file_err(path, format!("cannot open: {e}")))?;
    let mut b = ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| file_err(path, format!("not a readable parquet file: {e}")))?
        .with_batch_size(8192);
    if let Some(cols) = cols {
        let schema = b.schema().clone();
        let mut roots = Vec::new();
        for c in cols {
            match schema.fields().iter().position(|f| f.name() == c) {
                Some(i) => roots.push(i),
                None => return Err(file_err(path, format!("missing column '{c}'"))),
            }
        }
        let mask = ProjectionMask::roots(b.parquet_schema(), roots);
        b = b.with_projection(mask);
    }
    if let Some((start, len)) = rows {
        b = b.with_row_selection(RowSelection::from(vec![RowSelector::skip(start), RowSelector::select(len)]));
    }
    let reader = b.build().map_err(|e| file_err(path, format!("cannot read: {e}")))?;
    let mut out = Vec::new();
    for batch in reader {
        out.push(batch.map_err(|e| file_err(path, format!("cannot decode: {e}")))?);
    }
    Ok(out)
}

/// Top-level column names of a parquet file (schema only).
pub fn column_names(path: &Path) -> Result<Vec<String>> {
    let f = File::open(path).map_err(|e| file_err(path, format!("cannot open: {e}")))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| file_err(path, format!("not a readable parquet file: {e}")))?;
    Ok(b.schema().fields().iter().map(|f| f.name().clone()).collect())
}

fn column<'a>(batch: &'a RecordBatch, path: &Path, name: &str) -> Result<&'a ArrayRef> {
    batch.column_by_name(name).ok_or_else(|| file_err(path, format!("missing column '{name}'")))
}

/// Flatten a primitive array to f64 (nulls become NaN).
fn prim_f64(a: &dyn Array, out: &mut Vec<f64>) -> std::result::Result<(), String> {
    macro_rules! push {
        ($t:ty) => {{
            let p = a.as_primitive::<$t>();
            for i in 0..p.len() {
                out.push(if p.is_null(i) { f64::NAN } else { p.value(i) as f64 });
            }
        }};
    }
    match a.data_type() {
        DataType::Float32 => push!(Float32Type),
        DataType::Float64 => push!(Float64Type),
        DataType::Float16 => {
            let p = a.as_primitive::<Float16Type>();
            for i in 0..p.len() {
                out.push(if p.is_null(i) { f64::NAN } else { p.value(i).to_f64() });
            }
        }
        DataType::Int8 => push!(Int8Type),
        DataType::Int16 => push!(Int16Type),
        DataType::Int32 => push!(Int32Type),
        DataType::Int64 => push!(Int64Type),
        DataType::UInt8 => push!(UInt8Type),
        DataType::UInt16 => push!(UInt16Type),
        DataType::UInt32 => push!(UInt32Type),
        DataType::UInt64 => push!(UInt64Type),
        DataType::Boolean => {
            let p = a.as_boolean();
            for i in 0..p.len() {
                out.push(if p.is_null(i) { f64::NAN } else { p.value(i) as u8 as f64 });
            }
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            for i in 0..l.len() {
                prim_f64(l.value(i).as_ref(), out)?;
            }
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            for i in 0..l.len() {
                prim_f64(l.value(i).as_ref(), out)?;
            }
        }
        DataType::FixedSizeList(_, _) => {
            let l = a.as_fixed_size_list();
            for i in 0..l.len() {
                prim_f64(l.value(i).as_ref(), out)?;
            }
        }
        t => return Err(format!("has type {t}, expected numbers or lists of numbers")),
    }
    Ok(())
}

/// A numeric (possibly list-valued) column over all batches, flattened row-major; checks `dim` values per row.
pub fn f64_column(batches: &[RecordBatch], path: &Path, name: &str, dim: usize) -> Result<Vec<f64>> {
    let mut out = Vec::new();
    let mut rows = 0;
    for b in batches {
        let a = column(b, path, name)?;
        prim_f64(a.as_ref(), &mut out).map_err(|e| file_err(path, format!("column '{name}' {e}")))?;
        rows += a.len();
    }
    if out.len() != rows * dim {
        return Err(file_err(
            path,
            format!("column '{name}' has {} values for {rows} rows, expected {dim} per row", out.len()),
        ));
    }
    Ok(out)
}

/// An integer column (exact, no float round trip).
pub fn i64_column(batches: &[RecordBatch], path: &Path, name: &str) -> Result<Vec<i64>> {
    let mut out = Vec::new();
    for b in batches {
        let a = column(b, path, name)?;
        let bad = || file_err(path, format!("column '{name}' has type {}, expected integers", a.data_type()));
        match a.data_type() {
            DataType::Int64 => out.extend(a.as_primitive::<Int64Type>().iter().map(|v| v.unwrap_or(-1))),
            DataType::Int32 => out.extend(a.as_primitive::<Int32Type>().iter().map(|v| v.unwrap_or(-1) as i64)),
            DataType::UInt64 => out.extend(a.as_primitive::<UInt64Type>().iter().map(|v| v.map_or(-1, |x| x as i64))),
            DataType::UInt32 => out.extend(a.as_primitive::<UInt32Type>().iter().map(|v| v.map_or(-1, |x| x as i64))),
            DataType::Float64 | DataType::Float32 | DataType::List(_) | DataType::FixedSizeList(_, _) => {
                let mut f = Vec::new();
                prim_f64(a.as_ref(), &mut f).map_err(|_| bad())?;
                if f.len() != a.len() {
                    return Err(bad());
                }
                out.extend(f.into_iter().map(|x| x as i64));
            }
            _ => return Err(bad()),
        }
    }
    Ok(out)
}

fn strings_of(a: &dyn Array) -> Option<Vec<String>> {
    Some(match a.data_type() {
        DataType::Utf8 => a.as_string::<i32>().iter().map(|s| s.unwrap_or("").to_string()).collect(),
        DataType::LargeUtf8 => a.as_string::<i64>().iter().map(|s| s.unwrap_or("").to_string()).collect(),
        DataType::Utf8View => a.as_string_view().iter().map(|s| s.unwrap_or("").to_string()).collect(),
        _ => return None,
    })
}

/// A string column.
pub fn string_column(batches: &[RecordBatch], path: &Path, name: &str) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for b in batches {
        let a = column(b, path, name)?;
        out.extend(
            strings_of(a.as_ref()).ok_or_else(|| {
                file_err(path, format!("column '{name}' has type {}, expected strings", a.data_type()))
            })?,
        );
    }
    Ok(out)
}

/// A list-of-strings column (e.g. the episodes' `tasks`).
pub fn string_list_column(batches: &[RecordBatch], path: &Path, name: &str) -> Result<Vec<Vec<String>>> {
    let mut out = Vec::new();
    for b in batches {
        let a = column(b, path, name)?;
        let bad = || file_err(path, format!("column '{name}' has type {}, expected a list of strings", a.data_type()));
        match a.data_type() {
            DataType::List(_) => {
                let l = a.as_list::<i32>();
                for i in 0..l.len() {
                    out.push(strings_of(l.value(i).as_ref()).ok_or_else(bad)?);
                }
            }
            DataType::LargeList(_) => {
                let l = a.as_list::<i64>();
                for i in 0..l.len() {
                    out.push(strings_of(l.value(i).as_ref()).ok_or_else(bad)?);
                }
            }
            _ => out.extend(strings_of(a.as_ref()).ok_or_else(bad)?.into_iter().map(|s| vec![s])),
        }
    }
    Ok(out)
}

/// An image column as stored by LeRobot/HF datasets: struct {bytes: binary, path: string}, or plain binary.
pub fn image_bytes_column(batches: &[RecordBatch], path: &Path, name: &str) -> Result<Vec<Vec<u8>>> {
    fn bin(a: &dyn Array) -> Option<Vec<Vec<u8>>> {
        Some(match a.data_type() {
            DataType::Binary => a.as_binary::<i32>().iter().map(|v| v.unwrap_or(&[]).to_vec()).collect(),
            DataType::LargeBinary => a.as_binary::<i64>().iter().map(|v| v.unwrap_or(&[]).to_vec()).collect(),
            DataType::BinaryView => a.as_binary_view().iter().map(|v| v.unwrap_or(&[]).to_vec()).collect(),
            _ => return None,
        })
    }
    let mut out = Vec::new();
    for b in batches {
        let a = column(b, path, name)?;
        let bad = || file_err(path, format!("column '{name}' has type {}, expected image bytes", a.data_type()));
        let v = match a.data_type() {
            DataType::Struct(_) => {
                let s = a.as_struct();
                let bytes = s.column_by_name("bytes").ok_or_else(bad)?;
                bin(bytes.as_ref()).ok_or_else(bad)?
            }
            _ => bin(a.as_ref()).ok_or_else(bad)?,
        };
        out.extend(v);
    }
    Ok(out)
}

/// Row count over batches.
pub fn num_rows(batches: &[RecordBatch]) -> usize {
    batches.iter().map(|b| b.num_rows()).sum()
}
