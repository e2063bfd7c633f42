//! A blocking client of `graspmolmo serve`: the request types of [`crate::api`] to the server and
//! its answers back, with the server's errors as typed values (busy, rejected field, ...). Uses
//! the same HTTP stack, trusted roots and proxy settings as the downloads.

use std::time::Duration;

use graspmolmo_weights::http::HttpClient;

use crate::api::{ErrorBody, PlanRequest, PredictRequest, PredictResponse, ProposeRequest};
use crate::Prediction;

/// What can go wrong talking to a server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("the server at {url} is busy (HTTP 503: {message}); retry in {retry_after_s:?} s")]
    Busy {
        url: String,
        message: String,
        retry_after_s: Option<u64>,
    },
    #[error("the server rejected the request{}: {message}", .field.as_ref().map(|f| format!(" (field {f})")).unwrap_or_default())]
    Rejected {
        status: u16,
        field: Option<String>,
        message: String,
    },
    #[error("the server at {url} refused the token (HTTP 401): {message}")]
    Unauthorized { url: String, message: String },
    #[error("the server at {url} gave up on the request (HTTP {status}): {message}")]
    Failed {
        url: String,
        status: u16,
        message: String,
    },
    #[error("cannot reach the server at {url}: {reason}")]
    Connect { url: String, reason: String },
    #[error("{url}: unexpected answer: {reason}")]
    Protocol { url: String, reason: String },
}

impl ClientError {
    /// Whether the request itself (or the token) was at fault: bad input, not a server failure.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            ClientError::Rejected { .. } | ClientError::Unauthorized { .. }
        )
    }
}

/// A server's base URL (`http://127.0.0.1:8080`) and its token.
#[derive(Clone)]
pub struct Client {
    base: String,
    token: Option<String>,
    agent: ureq::Agent,
}

impl Client {
    /// `timeout` bounds the wait for each answer (give it the server's --request-timeout or more).
    pub fn new(base: &str, token: Option<String>, timeout: Duration) -> Result<Self, ClientError> {
        let base = base.trim_end_matches('/').to_string();
        let connect = |reason: String| ClientError::Connect {
            url: base.clone(),
            reason,
        };
        let http = HttpClient::from_env().map_err(|e| connect(e.to_string()))?;
        let agent = http
            .agent_for(&base, timeout)
            .map_err(|e| connect(e.to_string()))?;
        Ok(Self { base, token, agent })
    }

    pub fn base(&self) -> &str {
        &self.base
    }

    /// `POST /v1/predict`: one prediction per task, as `predict --json` gives them.
    pub fn predict(&self, req: &PredictRequest) -> Result<Vec<Prediction>, ClientError> {
        let r: PredictResponse = self.post("/v1/predict", req)?;
        Ok(r.into_predictions())
    }

    /// `POST /v1/propose`: the `propose --json` object.
    pub fn propose(&self, req: &ProposeRequest) -> Result<serde_json::Value, ClientError> {
        self.post("/v1/propose", req)
    }

    /// `POST /v1/plan`: the `execute --dry-run --json` object (or `{"status": "refused"}`).
    pub fn plan(&self, req: &PlanRequest) -> Result<serde_json::Value, ClientError> {
        self.post("/v1/plan", req)
    }

    /// `GET /v1/model`.
    pub fn model(&self) -> Result<serde_json::Value, ClientError> {
        self.get("/v1/model")
    }

    /// `GET /healthz`: true once the model is loaded.
    pub fn ready(&self) -> Result<bool, ClientError> {
        match self.get::<serde_json::Value>("/healthz") {
            Ok(v) => Ok(v["status"] == "ready"),
            Err(ClientError::Busy { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    fn request(&self, method: &str, path: &str) -> ureq::Request {
        let mut r = self
            .agent
            .request(method, &format!("{}{path}", self.base))
            .set("Accept", "application/json");
        if let Some(t) = &self.token {
            r = r.set("Authorization", &format!("Bearer {t}"));
        }
        r
    }

    fn post<B: serde::Serialize, T: serde::de::DeserializeOwned>(
        &self,
        path: &str,
        body: &B,
    ) -> Result<T, ClientError> {
        let url = format!("{}{path}", self.base);
        let bytes = serde_json::to_vec(body).map_err(|e| ClientError::Protocol {
            url: url.clone(),
            reason: e.to_string(),
        })?;
        let r = self
            .request("POST", path)
            .set("Content-Type", "application/json")
            .send_bytes(&bytes);
        self.answer(&url, r)
    }

    fn get<T: serde::de::DeserializeOwned>(&self, path: &str) -> Result<T, ClientError> {
        let url = format!("{}{path}", self.base);
        let r = self.request("GET", path).call();
        self.answer(&url, r)
    }

    fn answer<T: serde::de::DeserializeOwned>(
        &self,
        url: &str,
        r: Result<ureq::Response, ureq::Error>,
    ) -> Result<T, ClientError> {
        let protocol = |reason: String| ClientError::Protocol {
            url: url.to_string(),
            reason,
        };
        match r {
            Ok(resp) => {
                let text = resp.into_string().map_err(|e| protocol(e.to_string()))?;
                serde_json::from_str(&text).map_err(|e| protocol(e.to_string()))
            }
            Err(ureq::Error::Status(status, resp)) => {
                let retry_after_s = resp.header("Retry-After").and_then(|v| v.parse().ok());
                let text = resp.into_string().unwrap_or_default();
                let (field, message) = match serde_json::from_str::<ErrorBody>(&text) {
                    Ok(b) => (b.error.field, b.error.message),
                    Err(_) => (None, text.chars().take(300).collect()),
                };
                Err(match status {
                    503 => ClientError::Busy {
                        url: url.to_string(),
                        message,
                        retry_after_s,
                    },
                    401 => ClientError::Unauthorized {
                        url: url.to_string(),
                        message,
                    },
                    400..=499 | 501 => ClientError::Rejected {
                        status,
                        field,
                        message,
                    },
                    _ => ClientError::Failed {
                        url: url.to_string(),
                        status,
                        message,
                    },
                })
            }
            Err(e) => Err(ClientError::Connect {
                url: url.to_string(),
                reason: e.to_string(),
            }),
        }
    }
}
