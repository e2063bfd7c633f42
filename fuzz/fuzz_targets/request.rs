//! The service's request bodies (`POST /v1/predict`, `/v1/propose`, `/v1/plan`): JSON parsing
//! with field-named errors, then decoding of the images, intrinsics, candidates and cloud inside.
#![no_main]
use graspmolmo_predict::api::{self, PlanRequest, PredictRequest, ProposeRequest};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Some((which, body)) = graspmolmo_fuzz::select(data, 3) else {
        return;
    };
    match which {
        0 => {
            if let Ok(r) = api::parse_body::<PredictRequest>(body) {
                let _ = r.decode();
            }
        }
        1 => {
            if let Ok(r) = api::parse_body::<ProposeRequest>(body) {
                let _ = r.decode();
            }
        }
        _ => {
            if let Ok(r) = api::parse_body::<PlanRequest>(body) {
                let _ = api::decode_plan_cloud(&r);
            }
        }
    }
});
