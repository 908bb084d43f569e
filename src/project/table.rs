//! The results table as the paper's Table 1: one row per evaluation, grouped by env, with the
//! mean return and its 95% CI, the change against the base, and the paired difference where the
//! evaluation and its base ran on the same seeds, as CSV (for a spreadsheet or pandas) or
//! Markdown (for a paper draft or an issue). The admin page links both; `GET
//! /api/v1/results/table?format=csv|markdown` serves them.

use std::fmt::Write;

use crate::store::jobs::ResultRow;

/// What the table is written as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TableFormat {
    Csv,
    Markdown,
}

impl std::str::FromStr for TableFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "csv" => Ok(TableFormat::Csv),
            "markdown" | "md" => Ok(TableFormat::Markdown),
            other => Err(format!(
                "unknown table format {other:?}; use csv or markdown"
            )),
        }
    }
}

impl TableFormat {
    pub fn content_type(self) -> &'static str {
        match self {
            TableFormat::Csv => "text/csv; charset=utf-8",
            TableFormat::Markdown => "text/markdown; charset=utf-8",
        }
    }

    pub fn file_name(self) -> &'static str {
        match self {
            TableFormat::Csv => "results.csv",
            TableFormat::Markdown => "results.md",
        }
    }

    pub fn write(self, rows: &[ResultRow]) -> String {
        match self {
            TableFormat::Csv => csv(rows),
            TableFormat::Markdown => markdown(rows),
        }
    }
}

/// The rows by env (in the order each env first appears), each env's in evaluation order.
fn by_env(rows: &[ResultRow]) -> Vec<&ResultRow> {
    let mut envs: Vec<&str> = Vec::new();
    for r in rows {
        if !envs.contains(&r.env_id.as_str()) {
            envs.push(&r.env_id);
        }
    }
    envs.iter()
        .flat_map(|e| rows.iter().filter(move |r| r.env_id == *e))
        .collect()
}

/// The change against the base in percent of the base's mean return magnitude.
fn change_pct(r: &ResultRow) -> Option<f64> {
    match (r.change, r.base_mean_return) {
        (Some(c), Some(b)) if b != 0.0 => Some(100.0 * c / b.abs()),
        _ => None,
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| x.to_string()).unwrap_or_default()
}

/// One header line, then one line per evaluation; numbers in full precision, empty where a
/// value does not apply (no base, or no paired seeds).
pub fn csv(rows: &[ResultRow]) -> String {
    let mut out = String::from(
        "env,policy,checkpoint,episodes,seed,deterministic,mean_return,ci95,std_return,mean_length,\
         base_checkpoint,base_mean_return,base_ci95,change,change_pct,\
         paired_episodes,paired_mean_diff,paired_ci95,paired_win_rate,paired_change_pct,paired_significant\n",
    );
    for r in by_env(rows) {
        let p = r.paired.as_ref();
        let fields = [
            csv_field(&r.env_id),
            csv_field(&r.name),
            csv_field(&r.checkpoint),
            r.episodes.to_string(),
            r.seed.to_string(),
            r.deterministic.to_string(),
            r.mean_return.to_string(),
            r.ci95.to_string(),
            r.std_return.to_string(),
            r.mean_length.to_string(),
            csv_field(r.base_checkpoint.as_deref().unwrap_or("")),
            opt(r.base_mean_return),
            opt(r.base_ci95),
            opt(r.change),
            opt(change_pct(r)),
            p.map(|p| p.episodes.to_string()).unwrap_or_default(),
            opt(p.map(|p| p.mean_diff)),
            opt(p.map(|p| p.ci95)),
            opt(p.map(|p| p.win_rate)),
            opt(p.map(|p| p.change_pct)),
            p.map(|p| p.significant().to_string()).unwrap_or_default(),
        ];
        out.push_str(&fields.join(","));
        out.push('\n');
    }
    out
}

fn md_cell(s: &str) -> String {
    s.replace('|', "\\|").replace(['\n', '\r'], " ")
}

/// A Markdown table: env, policy, episodes, return (mean ± 95% CI), change against the base,
/// and the paired difference (mean ± 95% CI, in percent, win rate), marked "within noise"
/// where its CI includes zero.
pub fn markdown(rows: &[ResultRow]) -> String {
    let mut out = String::from(
        "| env | policy | episodes | return (mean ± 95% CI) | base | change vs base | paired vs base (same seeds) |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in by_env(rows) {
        let base = match (r.base_mean_return, r.base_ci95) {
            (Some(m), Some(c)) => format!("{m:.1} ± {c:.1}"),
            _ => "—".into(),
        };
        let change = match (r.change, change_pct(r)) {
            (Some(c), Some(p)) => format!("{c:+.1} ({p:+.1}%)"),
            (Some(c), None) => format!("{c:+.1}"),
            _ => "—".into(),
        };
        let paired = match &r.paired {
            Some(p) => format!(
                "{:+.1} ± {:.1} ({:+.1}%, n={}, wins {:.0}%){}",
                p.mean_diff,
                p.ci95,
                p.change_pct,
                p.episodes,
                100.0 * p.win_rate,
                if p.significant() {
                    ""
                } else {
                    ", within noise"
                }
            ),
            None => "—".into(),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {:.1} ± {:.1} | {} | {} | {} |",
            md_cell(&r.env_id),
            md_cell(&r.name),
            r.episodes,
            r.mean_return,
            r.ci95,
            base,
            change,
            paired
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::evaluation::Paired;

    fn row(id: i64, env: &str, name: &str, mean: f64, base: Option<(f64, Paired)>) -> ResultRow {
        ResultRow {
            id,
            job_id: None,
            name: name.into(),
            checkpoint: format!("jobs/{id}/policy"),
            env_id: env.into(),
            episodes: 100,
            seed: 1000,
            deterministic: true,
            mean_return: mean,
            std_return: 10.0,
            ci95: 2.0,
            mean_length: 100.0,
            base_checkpoint: base.as_ref().map(|_| "assets/pusher-bc".into()),
            base_mean_return: base.as_ref().map(|(m, _)| *m),
            base_ci95: base.as_ref().map(|_| 2.5),
            change: base.as_ref().map(|(m, _)| mean - m),
            paired: base.map(|(_, p)| p),
            created_at: 0,
        }
    }

    fn paired(diff: f64, ci: f64) -> Paired {
        Paired {
            episodes: 100,
            mean_diff: diff,
            ci95: ci,
            win_rate: 0.62,
            change_pct: 100.0 * diff / 40.0,
        }
    }

    fn rows() -> Vec<ResultRow> {
        vec![
            row(1, "Pusher-v5", "base", -40.0, None),
            row(2, "Humanoid-v5", "expert", 5100.0, None),
            row(
                3,
                "Pusher-v5",
                "dpo, \"kl\"",
                -36.0,
                Some((-40.0, paired(4.0, 1.5))),
            ),
            row(
                4,
                "Pusher-v5",
                "dpo|free",
                -39.5,
                Some((-40.0, paired(0.5, 1.0))),
            ),
        ]
    }

    #[test]
    fn csv_groups_by_env_quotes_names_and_leaves_what_does_not_apply_empty() {
        let text = csv(&rows());
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 5);
        let cols = lines[0].split(',').count();
        assert_eq!(cols, 21);
        // Pusher's three rows, then Humanoid's.
        assert!(lines[1].starts_with("Pusher-v5,base,"));
        assert!(
            lines[2].starts_with("Pusher-v5,\"dpo, \"\"kl\"\"\","),
            "{}",
            lines[2]
        );
        assert!(lines[3].starts_with("Pusher-v5,dpo|free,"));
        assert!(lines[4].starts_with("Humanoid-v5,expert,"));
        // No base: the base and paired columns are empty.
        assert!(lines[1].ends_with(",,,,,,,,,,,"), "{}", lines[1]);
        assert!(
            lines[2].contains(",-40,2.5,4,10,100,4,1.5,0.62,10,true"),
            "{}",
            lines[2]
        );
        assert!(lines[3].ends_with(",false"), "{}", lines[3]);
    }

    #[test]
    fn markdown_shows_mean_and_ci_the_change_and_says_when_it_is_within_noise() {
        let text = markdown(&rows());
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 6);
        assert_eq!(
            lines[2],
            "| Pusher-v5 | base | 100 | -40.0 ± 2.0 | — | — | — |"
        );
        assert_eq!(
            lines[3],
            "| Pusher-v5 | dpo, \"kl\" | 100 | -36.0 ± 2.0 | -40.0 ± 2.5 | +4.0 (+10.0%) | +4.0 ± 1.5 (+10.0%, n=100, wins 62%) |"
        );
        assert!(
            lines[4].starts_with("| Pusher-v5 | dpo\\|free |"),
            "{}",
            lines[4]
        );
        assert!(
            lines[4].ends_with(", within noise) |") || lines[4].ends_with("within noise |"),
            "{}",
            lines[4]
        );
        assert!(lines[5].starts_with("| Humanoid-v5 | expert |"));
        for l in &lines {
            assert_eq!(l.matches(" | ").count() + 2, 8, "seven cells: {l}");
        }
    }

    #[test]
    fn formats_parse_and_refuse_by_name() {
        assert_eq!("csv".parse::<TableFormat>(), Ok(TableFormat::Csv));
        assert_eq!("md".parse::<TableFormat>(), Ok(TableFormat::Markdown));
        let e = "xlsx".parse::<TableFormat>().unwrap_err();
        assert!(e.contains("xlsx") && e.contains("csv or markdown"), "{e}");
    }
}
