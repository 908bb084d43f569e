//! `/api/v1/models`: the models trajectories may name, and registering one from an uploaded
//! MJCF document. The document is checked for file references and sizes before MuJoCo sees it
//! (`sim::mjcf`), then compiled in a child process under memory and time limits: a hostile
//! model is refused with a 422 naming the limit, and the server never compiles in-process.
//! The child is killed when the request goes away (the client left), and one compile runs at
//! a time.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;
use utoipa::IntoParams;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::ApiAdmin;
use super::error::{ApiError, Errors};
use super::query::Params;
use crate::sim::{SimError, models};

pub fn router() -> OpenApiRouter<AppState> {
    // The largest MJCF document an upload may be.
    let max = crate::sim::mjcf::Limits::default().document_bytes as usize;
    OpenApiRouter::new()
        .routes(routes!(list_models, model))
        .layer(axum::extract::DefaultBodyLimit::max(max))
        .layer(tower_http::limit::RequestBodyLimitLayer::new(max))
}

/// A model's name and how pairlab's own rollouts of it run (defaults as `pairlab models add`).
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ModelParams {
    /// The name its trajectories give as `env_id`: 1 to 64 of A-Z a-z 0-9 . _ - (starting
    /// with a letter or digit; not a built-in env's or Gymnasium model's name).
    name: String,
    /// MuJoCo steps per env step (default 5).
    #[serde(default)]
    frame_skip: Option<usize>,
    /// Env steps per episode (default 200).
    #[serde(default)]
    max_steps: Option<usize>,
    /// Reset noise s: qpos0 + U(-s, s), velocities U(-s, s) (default 0.01).
    #[serde(default)]
    reset_noise: Option<f64>,
}

fn refused(e: SimError) -> ApiError {
    match e {
        SimError::ModelExists(m) => ApiError::new(StatusCode::CONFLICT, "exists", m),
        SimError::ModelFile { .. } | SimError::BadModelOptions(_) | SimError::ModelRefused(_) => {
            ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "bad_upload",
                e.to_string(),
            )
        }
        e => ApiError::internal(e),
    }
}

/// Register a MuJoCo model from a self-contained MJCF document (the raw body; a model with
/// mesh or texture files is registered with `pairlab models add`, which compiles them in).
/// Refused (the error names which): a taken or built-in name, a file reference, a size over a limit, a compile over its memory or time, MuJoCo's compile error, no actuators, a bad timestep or option.
#[utoipa::path(
    post,
    path = "/api/v1/models",
    tag = "uploads",
    security(("bearer" = [])),
    params(ModelParams),
    request_body(content = inline(super::openapi::Binary), content_type = "application/octet-stream", description = "an MJCF document (UTF-8 text, whatever the Content-Type), at most 16 MiB, referencing no file"),
    responses(
        (status = 201, description = "compiled, stored in the data dir and usable at once", body = crate::sim::models::ModelInfo),
        Errors
    )
)]
async fn model(
    State(state): State<AppState>,
    _: ApiAdmin,
    Params(q): Params<ModelParams>,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<models::ModelInfo>), ApiError> {
    let xml = String::from_utf8(body.to_vec()).map_err(|_| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "bad_upload",
            "the MJCF document is not UTF-8 text",
        )
    })?;
    let d = models::ModelMeta::default();
    let meta = models::ModelMeta {
        frame_skip: q.frame_skip.unwrap_or(d.frame_skip),
        max_steps: q.max_steps.unwrap_or(d.max_steps),
        reset_noise: q.reset_noise.unwrap_or(d.reset_noise),
        ..d
    };
    let limits = crate::sim::mjcf::Limits::from_env().map_err(ApiError::internal)?;
    // One compile at a time: each may use its whole memory limit, and the labelers' server
    // keeps the rest. Others wait their turn (a client that leaves leaves the queue).
    static COMPILES: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(1);
    let _turn = COMPILES.acquire().await.map_err(ApiError::internal)?;
    let data = state.config.data.clone();
    let prepared = tokio::task::spawn_blocking(move || {
        models::prepare(
            &data,
            &q.name,
            models::ModelSource::Xml(&xml),
            meta,
            &limits,
        )
    })
    .await
    .map_err(ApiError::internal)?
    .map_err(refused)?;
    let exe = state.config.exe.clone();
    // kill_on_drop: a client that leaves ends the compile with its request.
    let mut child = tokio::process::Command::from(prepared.command(&exe))
        .kill_on_drop(true)
        .spawn()
        .map_err(ApiError::internal)?;
    let mut stderr = child.stderr.take().expect("stderr is piped");
    let read_err = async move {
        use tokio::io::AsyncReadExt;
        let mut buf = Vec::new();
        let _ = (&mut stderr).take(64 << 10).read_to_end(&mut buf).await;
        let _ = tokio::io::copy(&mut stderr, &mut tokio::io::sink()).await;
        buf
    };
    let ended = tokio::time::timeout(prepared.wall_limit(), async {
        let (status, err) = tokio::join!(child.wait(), read_err);
        status.map(|s| (s, err))
    })
    .await;
    let ended = match ended {
        Ok(r) => Some(r.map_err(ApiError::internal)?),
        Err(_) => {
            let _ = child.kill().await;
            None
        }
    };
    let info = tokio::task::spawn_blocking(move || prepared.finish(ended))
        .await
        .map_err(ApiError::internal)?
        .map_err(refused)?;
    Ok((StatusCode::CREATED, Json(info)))
}

/// The models trajectories may name besides the native envs: Gymnasium's (built in) and the
/// data dir's.
#[utoipa::path(
    get,
    path = "/api/v1/models",
    tag = "uploads",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "every model", body = Vec<crate::sim::models::ModelInfo>),
        Errors
    )
)]
async fn list_models(
    State(state): State<AppState>,
    _: super::auth::ApiReader,
) -> Result<Json<Vec<models::ModelInfo>>, ApiError> {
    let data = state.config.data.clone();
    let list = tokio::task::spawn_blocking(move || {
        models::use_data_dir(&data);
        models::list()
    })
    .await
    .map_err(ApiError::internal)?
    .map_err(ApiError::internal)?;
    Ok(Json(list))
}
