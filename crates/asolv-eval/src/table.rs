//! The paper's tables (I and II): per encoder, the success rate and mean final reward of each
//! agent (a policy trained with its own seed, evaluated on the same rollouts), summarised as
//! mean +- standard deviation over agents (population standard deviation, NumPy's default).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentResult {
    pub seed: u64,
    pub success_rate: f64,
    pub mean_reward: f64,
    pub train_seconds: f64,
    pub eval_seconds: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub encoder: String,
    pub repr_dim: usize,
    pub agents: usize,
    pub rollouts: usize,
    pub success_rate_mean: f64,
    pub success_rate_std: f64,
    pub reward_mean: f64,
    pub reward_std: f64,
    pub per_agent: Vec<AgentResult>,
    /// Why the row has no figures (no agent was trained or evaluated), e.g. a baseline without
    /// its weights, whose random-init figures would mean nothing.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub not_run: Option<String>,
}

/// Mean and population standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    (m, (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
}

impl Row {
    pub fn new(encoder: String, repr_dim: usize, rollouts: usize, per_agent: Vec<AgentResult>) -> Row {
        let (success_rate_mean, success_rate_std) = mean_std(&per_agent.iter().map(|a| a.success_rate).collect::<Vec<_>>());
        let (reward_mean, reward_std) = mean_std(&per_agent.iter().map(|a| a.mean_reward).collect::<Vec<_>>());
        Row { encoder, repr_dim, agents: per_agent.len(), rollouts, success_rate_mean, success_rate_std, reward_mean, reward_std, per_agent, not_run: None }
    }

    /// A row without figures, saying why.
    pub fn not_run(encoder: String, repr_dim: usize, why: String) -> Row {
        Row { not_run: Some(why), ..Row::new(encoder, repr_dim, 0, vec![]) }
    }
}

/// `| Encoder | Repr. size | Success rate | Reward |` with `mean ± std`, as the paper prints it.
pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from("| Encoder | Repr. size | Agents x rollouts | Success rate (%) | Reward |\n|---|---:|---:|---:|---:|\n");
    for r in rows {
        if let Some(why) = &r.not_run {
            s += &format!("| {} | {} | - | {why} | - |\n", r.encoder, r.repr_dim);
            continue;
        }
        s += &format!(
            "| {} | {} | {} x {} | {:.1} ± {:.1} | {:.1} ± {:.1} |\n",
            r.encoder,
            r.repr_dim,
            r.agents,
            r.rollouts,
            100.0 * r.success_rate_mean,
            100.0 * r.success_rate_std,
            r.reward_mean,
            r.reward_std
        );
    }
    s
}

pub fn csv(rows: &[Row]) -> String {
    let mut s = String::from("encoder,repr_dim,agents,rollouts,success_rate_mean,success_rate_std,reward_mean,reward_std\n");
    for r in rows {
        let name = r.encoder.replace('"', "\"\"");
        if r.not_run.is_some() {
            s += &format!("\"{name}\",{},0,0,,,,\n", r.repr_dim);
            continue;
        }
        s += &format!(
            "\"{name}\",{},{},{},{},{},{},{}\n",
            r.repr_dim, r.agents, r.rollouts, r.success_rate_mean, r.success_rate_std, r.reward_mean, r.reward_std
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn agent(seed: u64, success_rate: f64, mean_reward: f64) -> AgentResult {
        AgentResult { seed, success_rate, mean_reward, train_seconds: 0.0, eval_seconds: 0.0 }
    }

    #[test]
    fn rows_summarise_agents_as_mean_and_population_std() {
        let r = Row::new("x".into(), 912, 100, vec![agent(0, 0.5, 40.0), agent(1, 0.7, 60.0), agent(2, 0.6, 50.0)]);
        assert!((r.success_rate_mean - 0.6).abs() < 1e-12);
        assert!((r.success_rate_std - (0.02f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!((r.reward_mean, r.agents), (50.0, 3));
        assert!((r.reward_std - (200.0f64 / 3.0).sqrt()).abs() < 1e-12);
        let md = markdown(&[r.clone()]);
        assert!(md.contains("| x | 912 | 3 x 100 | 60.0 ± 8.2 | 50.0 ± 8.2 |"), "{md}");
        let c = csv(&[r]);
        assert_eq!(c.lines().nth(1).unwrap().split(',').count(), 8);
    }

    #[test]
    fn a_row_that_was_not_run_says_why_instead_of_figures() {
        let r = Row::not_run("clip".into(), 512, "weights needed".into());
        assert_eq!((r.agents, r.rollouts, r.per_agent.len()), (0, 0, 0));
        let md = markdown(&[r.clone()]);
        assert!(md.contains("| clip | 512 | - | weights needed | - |"), "{md}");
        assert_eq!(csv(&[r.clone()]).lines().nth(1).unwrap(), "\"clip\",512,0,0,,,,");
        assert_eq!(serde_json::to_value(&r).unwrap()["not_run"], "weights needed");
        assert!(serde_json::to_value(Row::new("x".into(), 1, 1, vec![agent(0, 1.0, 1.0)])).unwrap().get("not_run").is_none());
    }
}
