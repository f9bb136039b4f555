//! Conversions between Python objects and the engine's values: JSON and TOML values,
//! override dicts, fields on a grid as numpy arrays, shots.

use crate::{engine_err, scenario_error};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use rats_engine::model::heightfield::Grid;
use rats_engine::model::lti::Laser;
use rats_engine::model::shot::Shot;
use rats_engine::plan::backend::BackendChoice;
use rats_engine::scenario::{Mode, Override};
use serde_json::{json, Value};

/// A JSON value as the Python object `json.loads` would give.
pub(crate) fn to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(n) => match (n.as_i64(), n.as_u64()) {
            (Some(i), _) => i.into_pyobject(py)?.into_any(),
            (None, Some(u)) => u.into_pyobject(py)?.into_any(),
            _ => PyFloat::new(py, n.as_f64().unwrap_or(f64::NAN)).into_any(),
        },
        Value::String(s) => PyString::new(py, s).into_any(),
        Value::Array(a) => {
            let l = PyList::empty(py);
            for x in a {
                l.append(to_py(py, x)?)?;
            }
            l.into_any()
        }
        Value::Object(o) => {
            let d = PyDict::new(py);
            for (k, x) in o {
                d.set_item(k, to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

/// A Python value as the TOML value of scenario field `field`.
pub(crate) fn to_toml(py: Python<'_>, obj: &Bound<'_, PyAny>, field: &str) -> PyResult<toml::Value> {
    if let Ok(b) = obj.cast::<PyBool>() {
        return Ok(toml::Value::Boolean(b.is_true()));
    }
    if obj.is_instance_of::<PyInt>() {
        return Ok(toml::Value::Integer(obj.extract()?));
    }
    if obj.is_instance_of::<PyFloat>() {
        return Ok(toml::Value::Float(obj.extract()?));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(toml::Value::String(s.to_str()?.to_string()));
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let items: Vec<Bound<'_, PyAny>> = obj.extract()?;
        return items
            .iter()
            .map(|x| to_toml(py, x, field))
            .collect::<PyResult<_>>()
            .map(toml::Value::Array);
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        let mut t = toml::Table::new();
        for (k, v) in d.iter() {
            let k: String = k.extract()?;
            let sub = format!("{field}.{k}");
            t.insert(k, to_toml(py, &v, &sub)?);
        }
        return Ok(toml::Value::Table(t));
    }
    // numpy scalars and other number-likes.
    if let Ok(b) = obj.extract::<bool>() {
        return Ok(toml::Value::Boolean(b));
    }
    if let Ok(i) = obj.extract::<i64>() {
        return Ok(toml::Value::Integer(i));
    }
    if let Ok(f) = obj.extract::<f64>() {
        return Ok(toml::Value::Float(f));
    }
    let repr = obj.repr().map(|r| r.to_string()).unwrap_or_else(|_| "?".into());
    Err(scenario_error(
        py,
        format!("override `{field}` = {repr}: a scenario field takes a bool, int, float, str, list or dict"),
        None,
        Some(field),
        Some(&repr),
    ))
}

pub(crate) fn overrides_of(py: Python<'_>, d: Option<&Bound<'_, PyDict>>) -> PyResult<Vec<Override>> {
    let mut out = Vec::new();
    if let Some(d) = d {
        for (k, v) in d.iter() {
            let field: String = k
                .extract()
                .map_err(|_| PyValueError::new_err(format!("override key {k}: a dotted field name (str)")))?;
            let value = to_toml(py, &v, &field)?;
            out.push((field, value));
        }
    }
    Ok(out)
}

pub(crate) fn grid_dict<'py>(py: Python<'py>, g: &Grid) -> PyResult<Bound<'py, PyAny>> {
    to_py(py, &json!(g))
}

/// A field on `g` as a `(ny, nx)` float32 array (row `iy`, column `ix`), as the `.npy`
/// files of a run folder hold it.
pub(crate) fn field<'py>(py: Python<'py>, g: &Grid, z: &[f32]) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, z.to_vec()).reshape([g.ny, g.nx])?.into_any())
}

/// Shots as an `(N, 7)` float64 array with the columns of `shots.csv`: `x_mm, y_mm, z_mm,
/// tilt_x_rad, tilt_y_rad, duty_pct, energy_j`.
pub(crate) fn shots_array<'py>(py: Python<'py>, shots: &[Shot], laser: &Laser) -> PyResult<Bound<'py, PyAny>> {
    let mut v = Vec::with_capacity(shots.len() * 7);
    for s in shots {
        let e = laser.energy_j(s).map_err(|e| engine_err(py, e))?;
        v.extend_from_slice(&[s.x_mm, s.y_mm, s.z_mm, s.tilt_x_rad, s.tilt_y_rad, s.duty_pct, e]);
    }
    Ok(PyArray1::from_vec(py, v).reshape([shots.len(), 7])?.into_any())
}

pub(crate) fn backend_choice(name: &str) -> PyResult<BackendChoice> {
    name.parse().map_err(PyValueError::new_err)
}

pub(crate) fn mode_of(name: Option<&str>) -> PyResult<Option<Mode>> {
    match name {
        None => Ok(None),
        Some("feedforward") => Ok(Some(Mode::Feedforward)),
        Some("feedback") => Ok(Some(Mode::Feedback)),
        Some(m) => Err(PyValueError::new_err(format!(
            "mode `{m}`: expected \"feedforward\" or \"feedback\" (or None for the scenario's run.mode)"
        ))),
    }
}
