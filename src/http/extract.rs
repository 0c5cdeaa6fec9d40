//! Query and path extractors whose rejections are problems: `400
//! /problems/invalid-parameter` with `parameter` naming the parameter and
//! `pointer` `/<name>`, the way body problems point into the body. axum's
//! own `Query` and `Path` answer plain text.

use super::ProblemResponse;
use crate::problem::{Kind, Problem};
use axum::extract::rejection::PathRejection;
use axum::extract::{FromRequestParts, Path};
use axum::http::request::Parts;
use serde::de::DeserializeOwned;

/// `Query<T>` with problem+json rejections naming the parameter.
#[derive(Debug, Clone)]
pub struct ProblemQuery<T>(pub T);

impl<T, S> FromRequestParts<S> for ProblemQuery<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ProblemResponse;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        decode_query(parts.uri.query().unwrap_or(""))
            .map(ProblemQuery)
            .map_err(ProblemResponse)
    }
}

/// Decodes a query string into `T`; the problem names the parameter at fault.
#[allow(clippy::result_large_err)] // the problem is the answer (see api)
pub fn decode_query<T: DeserializeOwned>(query: &str) -> Result<T, Problem> {
    let de = serde_urlencoded::Deserializer::new(form_urlencoded::parse(query.as_bytes()));
    serde_path_to_error::deserialize(de).map_err(|e| {
        let msg = crate::api::wording::scrub(&e.inner().to_string());
        let from_path = e
            .path()
            .iter()
            .filter_map(|s| match s {
                serde_path_to_error::Segment::Map { key } => Some(key.clone()),
                _ => None,
            })
            .next_back();
        // "unknown field `x`, expected ...", "missing field `z_mm`", "duplicate field `limit`"
        let from_msg = ["unknown field `", "missing field `", "duplicate field `"]
            .iter()
            .find_map(|pre| msg.strip_prefix(pre))
            .and_then(|rest| rest.split('`').next())
            .map(str::to_string);
        match from_msg.or(from_path) {
            Some(name) => Problem::param(Kind::InvalidParameter, &name, msg),
            None => Problem::new(
                Kind::InvalidParameter,
                format!("the query string could not be decoded: {msg}"),
            ),
        }
    })
}

/// `Path<T>` with problem+json rejections naming the parameter.
#[derive(Debug, Clone)]
pub struct ProblemPath<T>(pub T);

impl<T, S> FromRequestParts<S> for ProblemPath<T>
where
    T: DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = ProblemResponse;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        match Path::<T>::from_request_parts(parts, state).await {
            Ok(Path(v)) => Ok(ProblemPath(v)),
            Err(r) => Err(ProblemResponse(path_problem(&r))),
        }
    }
}

fn path_problem(r: &PathRejection) -> Problem {
    use axum::extract::path::ErrorKind;
    let detail = r.body_text();
    let key = match r {
        PathRejection::FailedToDeserializePathParams(e) => match e.kind() {
            ErrorKind::InvalidUtf8InPathParam { key } => Some(key.clone()),
            ErrorKind::ParseErrorAtKey { key, .. } => Some(key.clone()),
            ErrorKind::DeserializeError { key, .. } => Some(key.clone()),
            _ => None,
        },
        _ => None,
    };
    match key {
        Some(k) => Problem::param(Kind::InvalidParameter, &k, detail),
        None => Problem::new(Kind::InvalidParameter, detail),
    }
}
