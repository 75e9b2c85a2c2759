//! TOML documents to and from Python values, and dotted-key edits of a
//! configuration's text that keep its comments and layout (`Config.replace`).

use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use toml_edit::{Array, DocumentMut, InlineTable, Item, Table, Value};

/// A TOML value as a Python object (tables are dicts, arrays lists, datetimes strings).
fn value_to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::String(s) => PyString::new(py, s.value()).into_any(),
        Value::Integer(i) => i.value().into_pyobject(py)?.into_any(),
        Value::Float(f) => PyFloat::new(py, *f.value()).into_any(),
        Value::Boolean(b) => PyBool::new(py, *b.value()).to_owned().into_any(),
        Value::Datetime(d) => PyString::new(py, &d.value().to_string()).into_any(),
        Value::Array(a) => {
            let l = PyList::empty(py);
            for x in a.iter() {
                l.append(value_to_py(py, x)?)?;
            }
            l.into_any()
        }
        Value::InlineTable(t) => {
            let d = PyDict::new(py);
            for (k, x) in t.iter() {
                d.set_item(k, value_to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

fn item_to_py<'py>(py: Python<'py>, item: &Item) -> PyResult<Option<Bound<'py, PyAny>>> {
    Ok(match item {
        Item::None => None,
        Item::Value(v) => Some(value_to_py(py, v)?),
        Item::Table(t) => Some(table_to_py(py, t)?.into_any()),
        Item::ArrayOfTables(a) => {
            let l = PyList::empty(py);
            for t in a.iter() {
                l.append(table_to_py(py, t)?)?;
            }
            Some(l.into_any())
        }
    })
}

fn table_to_py<'py>(py: Python<'py>, t: &Table) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, item) in t.iter() {
        if let Some(v) = item_to_py(py, item)? {
            d.set_item(k, v)?;
        }
    }
    Ok(d)
}

/// The whole document as nested dicts.
pub fn document_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyDict>> {
    let doc: DocumentMut = text.parse().map_err(|e| PyValueError::new_err(format!("not a TOML document: {e}")))?;
    table_to_py(py, doc.as_table())
}

/// The document as nested dicts, each key it leaves out filled from the
/// document `defaults` (tables merged key by key, the text's values kept).
pub fn document_with_defaults_to_py<'py>(py: Python<'py>, text: &str, defaults: &str) -> PyResult<Bound<'py, PyDict>> {
    let d = document_to_py(py, text)?;
    fill_missing(&d, &document_to_py(py, defaults)?)?;
    Ok(d)
}

fn fill_missing(d: &Bound<'_, PyDict>, from: &Bound<'_, PyDict>) -> PyResult<()> {
    for (k, v) in from.iter() {
        match d.get_item(&k)? {
            None => d.set_item(k, v)?,
            Some(have) => {
                if let (Ok(a), Ok(b)) = (have.cast::<PyDict>(), v.cast::<PyDict>()) {
                    fill_missing(a, b)?;
                }
            }
        }
    }
    Ok(())
}

/// A Python value as a TOML value; `key` names it in errors.
fn py_to_value(key: &str, obj: &Bound<'_, PyAny>) -> PyResult<Value> {
    if obj.is_instance_of::<PyBool>() {
        return Ok(Value::from(obj.extract::<bool>()?));
    }
    if obj.is_instance_of::<PyInt>() {
        let i: i64 =
            obj.extract().map_err(|_| PyValueError::new_err(format!("`{key}`: integer out of the 64-bit range")))?;
        return Ok(Value::from(i));
    }
    if obj.is_instance_of::<PyFloat>() {
        return Ok(Value::from(obj.extract::<f64>()?));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(Value::from(s.to_cow()?.as_ref()));
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        let mut t = InlineTable::new();
        for (k, v) in d.iter() {
            let k: String =
                k.extract().map_err(|_| PyTypeError::new_err(format!("`{key}`: table keys must be strings")))?;
            let inner = format!("{key}.{k}");
            t.insert(&k, py_to_value(&inner, &v)?);
        }
        return Ok(Value::InlineTable(t));
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let mut a = Array::new();
        for (i, v) in obj.try_iter()?.enumerate() {
            a.push(py_to_value(&format!("{key}[{i}]"), &v?)?);
        }
        return Ok(Value::Array(a));
    }
    // numpy scalars and other numbers: through float().
    if let Ok(f) = obj.call_method0("__float__") {
        if !obj.hasattr("__index__")? {
            return Ok(Value::from(f.extract::<f64>()?));
        }
        let i: i64 = obj.call_method0("__index__")?.extract()?;
        return Ok(Value::from(i));
    }
    Err(PyTypeError::new_err(format!(
        "`{key}`: cannot store a {} in TOML (expected bool, int, float, str, list or dict)",
        obj.get_type().name()?
    )))
}

/// Applies `changes` ({"dotted.key": value}; `None` removes the key, so it
/// takes its default) to the document `text`, keeping its comments and layout;
/// returns the new text. The caller validates the result.
pub fn replace(text: &str, changes: &Bound<'_, PyDict>) -> PyResult<String> {
    let mut doc: DocumentMut = text.parse().map_err(|e| PyValueError::new_err(format!("not a TOML document: {e}")))?;
    for (k, v) in changes.iter() {
        let key: String = k
            .extract()
            .map_err(|_| PyTypeError::new_err("replace: keys must be dotted strings such as \"plant.mass_kg\""))?;
        let parts: Vec<&str> = key.split('.').collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(PyValueError::new_err(format!(
                "replace: `{key}` is not a dotted key such as \"plant.mass_kg\""
            )));
        }
        let value = if v.is_none() { None } else { Some(py_to_value(&key, &v)?) };
        set(doc.as_table_mut(), &key, &parts, value)?;
    }
    Ok(doc.to_string())
}

fn set(table: &mut Table, key: &str, parts: &[&str], value: Option<Value>) -> PyResult<()> {
    let Some((last, path)) = parts.split_last() else {
        return Ok(());
    };
    let mut here: &mut dyn toml_edit::TableLike = table;
    for (depth, part) in path.iter().enumerate() {
        if !here.contains_key(part) {
            if value.is_none() {
                return Ok(()); // removing a key that is not there
            }
            let mut t = Table::new();
            t.set_implicit(true);
            here.insert(part, Item::Table(t));
        }
        let prefix = parts[..=depth].join(".");
        here = here
            .get_mut(part)
            .and_then(|i| i.as_table_like_mut())
            .ok_or_else(|| PyValueError::new_err(format!("cannot set `{key}`: `{prefix}` is not a table")))?;
    }
    match value {
        None => {
            here.remove(last);
        }
        Some(mut v) => {
            // Keep the old value's comment and spacing.
            if let Some(Item::Value(old)) = here.get(last) {
                *v.decor_mut() = old.decor().clone();
            }
            here.insert(last, Item::Value(v));
        }
    }
    Ok(())
}

/// A TOML document from nested dicts (each dict a `[table]`; `None` values left out).
pub fn document_from_py(d: &Bound<'_, PyDict>) -> PyResult<String> {
    let mut doc = DocumentMut::new();
    fill(doc.as_table_mut(), "", d)?;
    Ok(doc.to_string())
}

fn fill(table: &mut Table, prefix: &str, d: &Bound<'_, PyDict>) -> PyResult<()> {
    for (k, v) in d.iter() {
        let k: String = k.extract().map_err(|_| PyTypeError::new_err("table keys must be strings"))?;
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        if v.is_none() {
            continue;
        }
        if let Ok(sub) = v.cast::<PyDict>() {
            let mut t = Table::new();
            t.set_implicit(true);
            fill(&mut t, &key, sub)?;
            table.insert(&k, Item::Table(t));
        } else {
            table.insert(&k, Item::Value(py_to_value(&key, &v)?));
        }
    }
    Ok(())
}
