//! The preference dataset as stored: which labels (human, synthetic or both; a labeler; a time
//! range; an agreement floor; not excluded) become export records. Used by the API's exports,
//! `pairlab export` and the DPO jobs, so all see exactly the same data; each reports what the
//! exclusions ([`crate::store::exclusions`]) left out ([`Excluded`]).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::data::export::{ExportFormat, ExportItem, Outcome, record};
use crate::data::objects::Objects;
use crate::data::prefs::{LabelSource, Provenance};
use crate::data::trajectory::Trajectory;
use crate::project::quality::pair_agreement;
use crate::store::StoreError;
use crate::store::exclusions::{self, Live};
use crate::store::labels::{Choice, LeftIs};
use crate::store::stats::{self, HumanLabel, LabelFilter};

/// Which labels: people's, the synthetic ones (the higher return wins), or both.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sources {
    #[default]
    Human,
    Synthetic,
    Both,
}

crate::serde_names!(Sources, "label source");

#[derive(Clone, Debug)]
pub struct Selection {
    pub sources: Sources,
    pub filter: LabelFilter,
    /// Human labels only on pairs whose labels agree at least this much (majority share).
    pub min_agreement: Option<f64>,
    /// Keep excluded labels in (default: left out, and reported).
    pub include_excluded: bool,
}

/// What the exclusions left out of a selection: the live human labels that its other filters
/// (labeler, time, project) kept but that are excluded, singly or with their labeler.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct Excluded {
    /// How many labels.
    pub labels: usize,
    /// How many of them per labeler.
    pub by_labeler: BTreeMap<String, usize>,
    /// Their ids, in order.
    pub label_ids: Vec<i64>,
}

/// A selection's records and what was excluded from them.
#[derive(Clone, Debug, Default)]
pub struct Chosen {
    pub items: Vec<ExportItem>,
    pub excluded: Excluded,
}

fn human_item(l: &HumanLabel) -> Option<ExportItem> {
    let outcome = match l.choice {
        Choice::CantTell => return None,
        Choice::Equal => Outcome::Tie,
        Choice::Left | Choice::Right if l.chosen_traj == Some(l.traj_a) => Outcome::First,
        Choice::Left | Choice::Right => Outcome::Second,
    };
    Some(ExportItem {
        pair_id: l.pair_id,
        source: LabelSource::Human,
        labeler: Some(l.labeler.clone()),
        first: l.object_a.clone(),
        second: l.object_b.clone(),
        outcome,
        first_on_left: Some(l.left_is == LeftIs::A),
        provenance: Provenance {
            label_id: l.id,
            labeled_at: l.created_at,
            key: Some(l.key.clone()),
            decision_ms: Some(l.decision_ms),
        },
        segment: l.segment(),
    })
}

/// The records `sel` picks, in label order (human first, then synthetic), without the
/// excluded labels (unless `sel.include_excluded`), and what was excluded.
pub async fn select(pool: &crate::store::Pool, sel: &Selection) -> Result<Chosen, StoreError> {
    let mut items = Vec::new();
    let mut excluded = Excluded::default();
    if matches!(sel.sources, Sources::Human | Sources::Both) {
        let live = if sel.include_excluded {
            Live::default()
        } else {
            exclusions::live(pool).await?
        };
        let (labels, out): (Vec<HumanLabel>, Vec<HumanLabel>) =
            stats::human_labels(pool, &sel.filter)
                .await?
                .into_iter()
                .partition(|l| !live.excludes(&l.labeler, l.id));
        for l in &out {
            *excluded.by_labeler.entry(l.labeler.clone()).or_default() += 1;
            excluded.label_ids.push(l.id);
        }
        excluded.labels = out.len();
        // A pair's agreement is over all its labels that are not excluded, whatever the other
        // filters keep: an excluded labeler's answers neither train nor vouch for a pair.
        let agreement: HashMap<i64, f64> = match sel.min_agreement {
            None => HashMap::new(),
            Some(_)
                if sel.filter.labeler.is_none()
                    && sel.filter.since.is_none()
                    && sel.filter.until.is_none() =>
            {
                pair_agreement(&labels)
            }
            Some(_) => {
                let mut all = stats::human_labels(pool, &LabelFilter::default()).await?;
                all.retain(|l| !live.excludes(&l.labeler, l.id));
                pair_agreement(&all)
            }
        };
        items.extend(
            labels
                .iter()
                .filter(|l| match sel.min_agreement {
                    Some(min) => agreement.get(&l.pair_id).is_some_and(|&a| a >= min),
                    None => true,
                })
                .filter_map(human_item),
        );
    }
    // Synthetic labels have no labeler: a labeler filter leaves them out.
    if matches!(sel.sources, Sources::Synthetic | Sources::Both) && sel.filter.labeler.is_none() {
        for s in stats::synthetic_labels(pool, &sel.filter).await? {
            let segment = s.segment();
            items.push(ExportItem {
                pair_id: s.pair_id,
                source: LabelSource::Synthetic,
                labeler: None,
                first: s.object_a,
                second: s.object_b,
                outcome: match s.chosen_traj {
                    Some(c) if c == s.traj_a => Outcome::First,
                    Some(_) => Outcome::Second,
                    None => Outcome::Tie,
                },
                first_on_left: None,
                provenance: Provenance {
                    label_id: s.pair_id,
                    labeled_at: s.created_at,
                    key: None,
                    decision_ms: None,
                },
                segment,
            });
        }
    }
    Ok(Chosen { items, excluded })
}

/// Builds each record's line (reading trajectories from the data dir, with a small cache) and
/// hands it to `sink`; stops at the first error. Returns the lines written.
pub fn write_lines(
    objects: &Objects,
    format: ExportFormat,
    items: &[ExportItem],
    mut sink: impl FnMut(String) -> std::io::Result<()>,
) -> std::io::Result<usize> {
    if format == ExportFormat::Parquet {
        return Err(std::io::Error::other(
            "parquet is not a line format (write_parquet writes it)",
        ));
    }
    let mut cache: HashMap<String, Trajectory> = HashMap::new();
    let mut load = |id: &str| -> std::io::Result<Trajectory> {
        if let Some(t) = cache.get(id) {
            return Ok(t.clone());
        }
        let t: Trajectory = objects
            .read_trajectory(id)
            .map_err(|e| std::io::Error::other(format!("object {id}: {e}")))?;
        if cache.len() > 256 {
            cache.clear();
        }
        cache.insert(id.to_string(), t.clone());
        Ok(t)
    };
    let mut n = 0;
    for item in items {
        let a = load(&item.first)?;
        let b = load(&item.second)?;
        if let Some(mut line) = record(format, item, &a, &b).map_err(std::io::Error::other)? {
            line.push('\n');
            sink(line)?;
            n += 1;
        }
    }
    Ok(n)
}

/// Writes the records to `path` (pairlab format), atomically: a temporary file, synced, then
/// renamed.
pub fn write_file(objects: &Objects, items: &[ExportItem], path: &Path) -> std::io::Result<usize> {
    use std::io::Write;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
    let n = {
        let mut w = std::io::BufWriter::new(tmp.as_file_mut());
        let n = write_lines(objects, ExportFormat::Pairlab, items, |l| {
            w.write_all(l.as_bytes())
        })?;
        w.flush()?;
        n
    };
    tmp.as_file().sync_data()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(n)
}

/// Writes the records to `path` as pairlab preference records whose trajectories are named by
/// reference to the store's objects (relative to `path`'s folder when it lies in the data dir),
/// atomically; nothing is read or copied, so a DPO job's preference file stays small however
/// long the episodes. Returns the records written.
pub fn write_refs(objects: &Objects, items: &[ExportItem], path: &Path) -> std::io::Result<usize> {
    use crate::data::prefs::{Preference, TrajectoryRef};
    use std::io::Write;
    let dir = path.parent().unwrap_or(Path::new("."));
    // `../` once per folder between `dir` and the data dir.
    let up = dir
        .strip_prefix(objects.root())
        .ok()
        .map(|rel| "../".repeat(rel.components().count()));
    let file_of = |id: &str| -> std::io::Result<std::path::PathBuf> {
        let p = objects.trajectory_path(id).map_err(std::io::Error::other)?;
        Ok(match (&up, p.strip_prefix(objects.root())) {
            (Some(up), Ok(rel)) => Path::new(up).join(rel),
            _ => p,
        })
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
    let mut n = 0;
    {
        let mut w = std::io::BufWriter::new(tmp.as_file_mut());
        for item in items {
            let (chosen, rejected, chosen_is_first) = match item.outcome {
                Outcome::First | Outcome::Tie => (&item.first, &item.second, true),
                Outcome::Second => (&item.second, &item.first, false),
            };
            let p = Preference {
                pair_id: item.pair_id.to_string(),
                source: item.source,
                labeler: item.labeler.clone(),
                tie: item.outcome == Outcome::Tie,
                chosen: TrajectoryRef::File {
                    file: file_of(chosen)?,
                    index: 0,
                },
                rejected: TrajectoryRef::File {
                    file: file_of(rejected)?,
                    index: 0,
                },
                shown_left: item.first_on_left.map(|f| {
                    if f == chosen_is_first {
                        "chosen"
                    } else {
                        "rejected"
                    }
                    .to_string()
                }),
                provenance: Some(item.provenance.clone()),
                segment: item.segment,
            };
            serde_json::to_writer(&mut w, &p)?;
            w.write_all(b"\n")?;
            n += 1;
        }
        w.flush()?;
    }
    tmp.as_file().sync_data()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(n)
}

/// What `write_parquet` wrote.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ParquetExport {
    pub preferences: usize,
    pub trajectories: usize,
}

/// The trajectories `items` name, each once, in order of first mention.
fn trajectory_ids(items: &[ExportItem]) -> Vec<&str> {
    let mut seen = std::collections::HashSet::new();
    items
        .iter()
        .flat_map(|i| [i.first.as_str(), i.second.as_str()])
        .filter(|id| seen.insert(*id))
        .collect()
}

/// Why a Minari export was not written.
#[derive(Debug, thiserror::Error)]
pub enum MinariExportError {
    #[error("no labels selected: there are no trajectories to export")]
    NoLabels,
    #[error(transparent)]
    Objects(#[from] crate::data::objects::ObjectError),
    #[error(transparent)]
    Write(#[from] crate::data::minari::write::MinariWriteError),
}

/// Writes the trajectories the labels name, each once, as Minari dataset `dataset_id` under
/// `root` (`minari.load_dataset(dataset_id)` with `MINARI_DATASETS_PATH=root`). Each episode's
/// `pairlab_id` attribute is its object id, the `chosen`/`rejected` of the Parquet preference
/// export. One env only; nothing is left behind on a refusal.
pub fn write_minari(
    objects: &Objects,
    items: &[ExportItem],
    root: &Path,
    dataset_id: &str,
    about: crate::data::minari::write::Description,
) -> Result<crate::data::minari::write::MinariExport, MinariExportError> {
    use crate::data::minari::write::MinariWriter;
    let ids = trajectory_ids(items);
    let Some(first) = ids.first() else {
        return Err(MinariExportError::NoLabels);
    };
    let t0 = objects.read_trajectory(first)?;
    let spec = crate::sim::EnvSpec {
        id: t0.env_id,
        humanoid_obs: t0.obs_layout.unwrap_or_default(),
    };
    let mut w = MinariWriter::create(root, dataset_id, spec, about)?;
    w.write(&t0, first)?;
    for id in &ids[1..] {
        w.write(&objects.read_trajectory(id)?, id)?;
    }
    Ok(w.finish()?)
}

/// Writes the labels as Parquet preference rows to `prefs`, and, with `trajectories`, each
/// trajectory they name once (its object id in column `id`) to that file; both atomically
/// (temporary files renamed into place once whole). The trajectories file holds one env:
/// labels of several envs are refused, naming them.
pub fn write_parquet(
    objects: &Objects,
    items: &[ExportItem],
    prefs: Option<&Path>,
    trajectories: Option<&Path>,
) -> std::io::Result<ParquetExport> {
    use crate::data::columnar;
    fn other<E: Into<Box<dyn std::error::Error + Send + Sync>>>(e: E) -> std::io::Error {
        std::io::Error::other(e)
    }
    let temp_beside = |p: &Path| {
        let dir = p.parent().filter(|d| !d.as_os_str().is_empty());
        tempfile::NamedTempFile::new_in(dir.unwrap_or(Path::new(".")))
    };
    let mut done = ParquetExport {
        preferences: items.len(),
        trajectories: 0,
    };
    // The trajectories first: a refusal (several envs) leaves neither file.
    let traj_tmp = match trajectories {
        None => None,
        Some(path) => {
            let ids = trajectory_ids(items);
            let tmp = temp_beside(path)?;
            let mut writer: Option<(columnar::Layout, parquet::arrow::ArrowWriter<std::fs::File>)> =
                None;
            for chunk in ids.chunks(16) {
                let ts: Vec<Trajectory> = chunk
                    .iter()
                    .map(|id| objects.read_trajectory(id).map_err(other))
                    .collect::<Result<_, _>>()?;
                let (layout, w) = match &mut writer {
                    Some(w) => w,
                    None => {
                        let layout = columnar::Layout::of(&ts[0]);
                        let schema = columnar::schema_with_ids(&layout);
                        let w = parquet::arrow::ArrowWriter::try_new(
                            tmp.as_file().try_clone()?,
                            schema.clone(),
                            Some(columnar::properties(&schema)),
                        )
                        .map_err(other)?;
                        writer.insert((layout, w))
                    }
                };
                if let Some(t) = ts.iter().find(|t| layout.mismatch(t).is_some()) {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidInput,
                        format!(
                            "the labels cover trajectories of {} and {}: a trajectories file holds one env",
                            layout.env_id, t.env_id
                        ),
                    ));
                }
                let refs: Vec<&Trajectory> = ts.iter().collect();
                let b = columnar::batch_with_ids(layout, &refs, chunk).map_err(other)?;
                w.write(&b).map_err(other)?;
                done.trajectories += ts.len();
            }
            if let Some((_, w)) = writer {
                w.close().map_err(other)?;
            } else {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    "no labels selected: there are no trajectories to export",
                ));
            }
            tmp.as_file().sync_all()?;
            Some((tmp, path))
        }
    };
    if let Some(prefs) = prefs {
        let tmp = temp_beside(prefs)?;
        let schema = crate::data::export::preferences_schema();
        let props = parquet::file::properties::WriterProperties::builder()
            .set_compression(parquet::basic::Compression::ZSTD(Default::default()))
            .build();
        let mut w =
            parquet::arrow::ArrowWriter::try_new(tmp.as_file().try_clone()?, schema, Some(props))
                .map_err(other)?;
        for chunk in items.chunks(8192) {
            w.write(&crate::data::export::preferences_batch(chunk).map_err(other)?)
                .map_err(other)?;
        }
        w.close().map_err(other)?;
        tmp.as_file().sync_all()?;
        tmp.persist(prefs).map_err(|e| e.error)?;
    }
    if let Some((tmp, path)) = traj_tmp {
        tmp.persist(path).map_err(|e| e.error)?;
    }
    Ok(done)
}
